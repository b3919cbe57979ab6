"""One RGB-D frame as plain arrays, and the checks every source applies to it.

Depth is always float32 metres once it is in an RGBDFrame; the unit a file
stores it in is resolved here, once, so that no later stage guesses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vrmi.errors import VrmiError
from vrmi.records import Intrinsics

# Metres per stored count for the names users know. "tum" is the TUM RGB-D
# benchmark's 5000 counts per metre; "sr305" the RealSense SR300/SR305 0.125 mm.
DEPTH_UNITS: dict[str, float] = {
    "m": 1.0,
    "cm": 0.01,
    "mm": 0.001,
    "0.1mm": 1e-4,
    "0.125mm": 1.25e-4,
    "sr305": 1.25e-4,
    "tum": 1.0 / 5000.0,
}

# Median depth of a hand or a room must fall in this range once scaled, else the
# unit is wrong (a mm image read as metres gives ~800 m, and so on).
_PLAUSIBLE_MEDIAN_M = (0.05, 20.0)


class EmptyFrameError(VrmiError):
    """A frame with no valid depth, or with nothing left once the background is removed."""


@dataclass(frozen=True)
class RGBDFrame:
    """One registered depth image, optionally with colour, and its camera.

    depth: (H, W) float32, metres along the optical axis, 0 where nothing was measured.
    color: (H, W, 3) uint8 RGB registered to depth, or None (depth-only cameras).
    Camera space: x right, y down, z forward (OpenCV).
    """

    index: int
    time_s: float
    depth: np.ndarray
    intrinsics: Intrinsics
    color: np.ndarray | None = None
    name: str = ""  # the input (file, camera) this frame came from, for messages
    mask: np.ndarray | None = None  # (H, W) bool hand mask from the pose pipeline, or None


def depth_unit(unit: object, what: str) -> float:
    """Metres per stored depth count for a unit name or number; VrmiError if unknown."""
    if unit is None:
        raise VrmiError(f"{what}: depth unit unknown; give one of {', '.join(DEPTH_UNITS)} "
                        "or a number of metres per count")
    if isinstance(unit, bool) or not isinstance(unit, (int, float, str)):
        raise VrmiError(f"{what}: depth unit {unit!r} must be a name or a number of metres per count")
    if isinstance(unit, (int, float)):
        value = float(unit)
    else:
        key = unit.strip().lower()
        if key in DEPTH_UNITS:
            return DEPTH_UNITS[key]
        try:
            value = float(key)
        except ValueError:
            raise VrmiError(f"{what}: depth unit {unit!r} is unknown; use one of "
                            f"{', '.join(DEPTH_UNITS)} or a number of metres per count") from None
    if not (math.isfinite(value) and value > 0):
        raise VrmiError(f"{what}: depth unit {unit!r} must be a positive number of metres per count")
    return value


def make_frame(
    index: int,
    time_s: float,
    raw_depth: np.ndarray,
    unit_m: float | None,
    intrinsics: Intrinsics | None,
    color: np.ndarray | None = None,
    name: str = "",
    mask: np.ndarray | None = None,
) -> RGBDFrame:
    """Validate one frame and convert depth to float32 metres.

    raw_depth: (H, W) integer counts (times unit_m) or float metres (unit_m 1.0);
    color: (H, W, 3) uint8 RGB or (H, W) grey. Raises VrmiError naming `name`.
    """
    what = name or f"frame {index}"
    if intrinsics is None:
        raise VrmiError(f"{what}: missing camera intrinsics (fx, fy, cx, cy); pass --intrinsics")
    depth = np.asarray(raw_depth)
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[:, :, 0]
    if depth.ndim != 2:
        raise VrmiError(f"{what}: depth must be a single-channel image, got shape {depth.shape}")
    if np.issubdtype(depth.dtype, np.floating):
        unit_m = 1.0 if unit_m is None else unit_m
    elif unit_m is None:
        depth_unit(None, what)
    metres = depth.astype(np.float32) * np.float32(unit_m)
    metres[~np.isfinite(metres)] = 0.0
    metres[metres < 0] = 0.0
    h, w = metres.shape
    if color is not None:
        color = np.asarray(color)
        if color.ndim == 2:
            color = np.repeat(color[:, :, None], 3, axis=2)
        if color.shape[:2] != (h, w):
            raise VrmiError(f"{what}: depth is {w}x{h} but colour is {color.shape[1]}x{color.shape[0]};"
                            " they must be registered at the same size")
        if color.dtype != np.uint8:
            raise VrmiError(f"{what}: colour must be 8-bit, got {color.dtype}")
        color = np.ascontiguousarray(color[:, :, :3])
    if (intrinsics.width, intrinsics.height) != (w, h):
        raise VrmiError(f"{what}: intrinsics are for {intrinsics.width}x{intrinsics.height} "
                        f"but depth is {w}x{h}")
    if mask is not None and mask.shape != (h, w):
        raise VrmiError(f"{what}: hand mask is {mask.shape[1]}x{mask.shape[0]} but depth is {w}x{h}")
    valid = metres[metres > 0]
    if valid.size:
        med = float(np.median(valid))
        lo, hi = _PLAUSIBLE_MEDIAN_M
        if not lo <= med <= hi:
            raise VrmiError(f"{what}: depth in an unknown unit: median {med:.3g} m after scaling by "
                            f"{unit_m:g} m per count; check --depth-unit")
    return RGBDFrame(index, float(time_s), metres, intrinsics, color, name, mask)
