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

Every writer replaces its file atomically: a reader (or a crash) never sees a
half-written export, and a failed export leaves nothing behind.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import TYPE_CHECKING

from vrmi.errors import VrmiError

if TYPE_CHECKING:  # pragma: no cover
    from vrmi.export.frames_json import write_frames_json
    from vrmi.export.gltf import write_glb
    from vrmi.export.skin_texture import neutral_skin_png

__all__ = ["write_glb", "write_frames_json", "neutral_skin_png", "write_atomic"]

_LAZY = {
    "write_glb": "vrmi.export.gltf",
    "write_frames_json": "vrmi.export.frames_json",
    "neutral_skin_png": "vrmi.export.skin_texture",
}


def __getattr__(name: str):
    # Lazy re-exports: the writers import numpy/pygltflib/PIL only when used,
    # and the submodules can import write_atomic from here without a cycle.
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def write_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write data to path via a temporary file in the same folder and a rename.

    The file appears complete or not at all; on any failure the temporary file
    is removed and a VrmiError naming the path and the cause is raised.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        # O_EXCL: never clobber someone else's file; mode 0o666 honours the umask.
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    except OSError as e:
        raise VrmiError(f"cannot write {path}: {e.strerror or e}") from e
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        if isinstance(e, OSError):
            raise VrmiError(f"cannot write {path}: {e.strerror or e}") from e
        raise
