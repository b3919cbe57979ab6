"""Parametric, skinned, UV-mapped hand models behind one interface.

Entry point: ``load_hand_model(side, mano_path=None)``. The default is the open
Anny hand; pass a user's own MANO_RIGHT.pkl / MANO_LEFT.pkl to use MANO.
Models are built once and cached under the user's cache directory.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from vrmi.hand.model import FINGERS, KEYPOINT_BONES, KEYPOINT_NAMES, HandModel, HandShape, RestHand

__all__ = ["load_hand_model", "HandModel", "HandShape", "KEYPOINT_NAMES", "KEYPOINT_BONES",
           "FINGERS", "RestHand", "cache_dir", "check_hand_length_mm"]

# Wrist crease to middle fingertip, adults and children: outside it, a typo or the wrong unit.
HAND_LENGTH_RANGE_MM = (80.0, 300.0)

_CACHE_VERSION = 3


def cache_dir() -> Path:
    """vrmi's cache folder ($VRMI_CACHE_DIR, else the platform's user cache)."""
    import platformdirs

    return Path(os.environ.get("VRMI_CACHE_DIR") or platformdirs.user_cache_dir("vrmi"))


def check_hand_length_mm(value: float | None, what: str = "--hand-length-mm") -> float | None:
    """value, if it is a hand's length in millimetres (or None: not given); else VrmiError."""
    from vrmi.errors import VrmiError

    lo, hi = HAND_LENGTH_RANGE_MM
    if value is not None and not lo <= value <= hi:
        raise VrmiError(f"{what} {value}: not a hand length ({lo:.0f}-{hi:.0f} mm)")
    return value


def load_hand_model(side: str = "right", mano_path: str | Path | None = None) -> HandModel:
    """The hand model for one side ("right" or "left")."""
    if side not in ("right", "left"):
        raise ValueError(f"hand side must be 'right' or 'left', not {side!r}")
    if mano_path is not None:
        from vrmi.hand.mano import load_mano

        return load_mano(mano_path, side)
    path = cache_dir() / f"anny-hand-{side}-v{_CACHE_VERSION}.npz"
    from vrmi.hand.anny_hand import build_anny_hand, keypoint_offsets

    if path.exists():
        with np.load(path) as data:
            # The offsets from the table, not the cache: a recalibration needs no rebuild.
            return dataclasses.replace(HandModel.from_arrays(dict(data)),
                                       keypoint_offsets=keypoint_offsets(side))

    model = build_anny_hand(side)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
    np.savez(tmp, **model.to_arrays())
    tmp.replace(path)  # atomic: a concurrent reader never sees half a cache
    return model
