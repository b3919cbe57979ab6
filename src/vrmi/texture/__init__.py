"""The patient's own skin on the model: texture maps from photos and video.

- ``texture_from_photos(palm_bgr, back_bgr, ...)`` (photos.py): the complete
  texture from a photo of the palm and one of the back.
- ``TextureFuser(model, rest, K, width, height, size=1024)`` (fusion.py):
  online fusion over a video's key frames, for the pose pipeline.
- ``refine_pose`` / ``refine_track`` (alignment.py): the fit tightened against
  the hand's silhouette, for one photo or over a recording (whose poses then
  carry the corrections, so the texture and the poses it is shown on agree).
- formats.py: PNG / JPEG / WebP encoding and the session channels.

The layout and the channels are documented in docs/texture.md.
"""

from vrmi.texture.atlas import Atlas, build_atlas
from vrmi.texture.fusion import FusionOptions, KeyFrame, TextureFuser, TextureState

__all__ = ["Atlas", "build_atlas", "FusionOptions", "KeyFrame", "TextureFuser", "TextureState"]
