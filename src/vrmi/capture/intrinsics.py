"""Camera intrinsics from a JSON file, else a documented default field of view."""

from __future__ import annotations

import json
import math
from pathlib import Path

from vrmi.errors import VrmiError
from vrmi.recording.frames import Intrinsics

# A typical phone or laptop camera's horizontal field of view, used when the user
# gives no calibration; every output that relies on it says so ("default-fov").
DEFAULT_HFOV_DEG = 60.0


def default_intrinsics(width: int, height: int) -> Intrinsics:
    f = (width / 2) / math.tan(math.radians(DEFAULT_HFOV_DEG) / 2)
    return Intrinsics(f, f, width / 2, height / 2, width, height, source="default-fov")


def check_intrinsics(intr: Intrinsics, where: str | Path) -> Intrinsics:
    """intr, if it can be a camera; else VrmiError naming `where`."""
    values = (intr.fx, intr.fy, intr.cx, intr.cy)
    if not all(math.isfinite(v) for v in values) or min(intr.fx, intr.fy, intr.width, intr.height) <= 0:
        raise VrmiError(f"{where}: bad intrinsics, focal lengths and sizes must be positive")
    if not (0 <= intr.cx <= intr.width and 0 <= intr.cy <= intr.height):
        raise VrmiError(f"{where}: bad intrinsics, principal point ({intr.cx}, {intr.cy}) outside "
                        f"the {intr.width}x{intr.height} image")
    return intr


def load_intrinsics(path: str | Path, width: int, height: int) -> Intrinsics:
    """Read {"fx", "fy", "cx", "cy"[, "width", "height"]} or {"K": 3x3}.

    A calibration made at another resolution is rescaled to (width, height).
    """
    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError) as e:
        raise VrmiError(f"{p}: cannot read intrinsics ({e.strerror or e})") from None
    except json.JSONDecodeError as e:
        raise VrmiError(f"{p}: not JSON ({e.msg} at line {e.lineno})") from None
    try:
        if "K" in d:
            K = d["K"]
            fx, fy, cx, cy = float(K[0][0]), float(K[1][1]), float(K[0][2]), float(K[1][2])
        else:
            fx, fy, cx, cy = (float(d[k]) for k in ("fx", "fy", "cx", "cy"))
        w0, h0 = int(d.get("width", width)), int(d.get("height", height))
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise VrmiError(f"{p}: bad intrinsics, need fx, fy, cx, cy or K ({e})") from None
    check_intrinsics(Intrinsics(fx, fy, cx, cy, w0, h0), p)
    sx, sy = width / w0, height / h0
    return Intrinsics(fx * sx, fy * sy, cx * sx, cy * sy, width, height, source="file")
