"""The patient's own skin on the model: texture maps from photos and video.

- ``texture_from_photos(palm_bgr, back_bgr, ...)`` (photos.py): the complete
  texture from a photo of the palm and one of the back.
- ``TextureFuser(model, rest, K, width, height, size=1024)`` (fuser.py):
  online fusion over a video's key frames, for the pose pipeline;
  ``BackgroundFuser`` (background.py) does the same in a worker process.
- keyframes.py: which frames feed the texture, and their partial textures;
  state.py and texels.py: the views kept per texel and how they are fused.
- formats.py: PNG / JPEG / WebP encoding and the session channels.

The layout and the channels are documented in docs/texture.md.
"""

from vrmi.texture.atlas import Atlas, build_atlas
from vrmi.texture.background import BackgroundFuser
from vrmi.texture.fuser import TextureFuser
from vrmi.texture.keyframes import KeyFrame, KeyFrameChooser
from vrmi.texture.options import FusionOptions
from vrmi.texture.state import TextureState

__all__ = ["Atlas", "build_atlas", "BackgroundFuser", "FusionOptions", "KeyFrame",
           "KeyFrameChooser", "TextureFuser", "TextureState"]
