"""Export a fitted recording for viewers: an animated, skinned glTF hand and a
per-frame keypoint JSON.

- ``write_glb(path, model, shape, times, quats, translations, texture_png=None)``
  (vrmi.export.gltf): one skinned, textured mesh, a joint skeleton and one
  animation, in glTF's Y-up frame (a top node turns camera space into it).
- ``write_frames_json(path, model, shape, intrinsics, times, tracked, quats,
  translations)`` (vrmi.export.frames_json): 3D keypoints in camera space and
  their 2D projections, per frame, null where the hand was not tracked.
- ``neutral_skin_png(size=512)`` (vrmi.export.skin_texture): the default
  base colour texture.

Every writer replaces its file atomically (vrmi.files.write_atomic): a reader (or a crash) never sees a
half-written export, and a failed export leaves nothing behind.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    from vrmi.export.frames_json import write_frames_json
    from vrmi.export.gltf import write_glb
    from vrmi.export.skin_texture import neutral_skin_png

__all__ = ["write_glb", "write_frames_json", "neutral_skin_png"]

_LAZY = {
    "write_glb": "vrmi.export.gltf",
    "write_frames_json": "vrmi.export.frames_json",
    "neutral_skin_png": "vrmi.export.skin_texture",
}


def __getattr__(name: str) -> object:
    # Lazy re-exports: the writers import numpy/pygltflib/PIL only when used.
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
