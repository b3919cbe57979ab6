"""Parametric, skinned, UV-mapped hand models behind one interface.

Entry point: ``load_hand_model(side, mano_path=None)``. The default is the open
Anny hand; pass a user's own MANO_RIGHT.pkl / MANO_LEFT.pkl to use MANO.
Models are built once and cached under the user's cache directory.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from vrmi.hand.model import FINGERS, KEYPOINT_BONES, KEYPOINT_NAMES, HandModel, HandShape, RestHand

__all__ = ["load_hand_model", "HandModel", "HandShape", "KEYPOINT_NAMES", "KEYPOINT_BONES",
           "FINGERS", "RestHand", "cache_dir"]

_CACHE_VERSION = 3


def cache_dir() -> Path:
    """vrmi's cache folder ($VRMI_CACHE_DIR, else the platform's user cache)."""
    import platformdirs

    return Path(os.environ.get("VRMI_CACHE_DIR") or platformdirs.user_cache_dir("vrmi"))


def load_hand_model(side: str = "right", mano_path: str | Path | None = None) -> HandModel:
    """The hand model for one side ("right" or "left")."""
    if side not in ("right", "left"):
        raise ValueError(f"hand side must be 'right' or 'left', not {side!r}")
    if mano_path is not None:
        from vrmi.hand.mano import load_mano

        return load_mano(mano_path, side)
    path = cache_dir() / f"anny-hand-{side}-v{_CACHE_VERSION}.npz"
    if path.exists():
        with np.load(path) as data:
            return HandModel.from_arrays(dict(data))
    from vrmi.hand.anny_hand import build_anny_hand

    model = build_anny_hand(side)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
    np.savez(tmp, **model.to_arrays())
    tmp.replace(path)  # atomic: a concurrent reader never sees half a cache
    return model
