"""Camera intrinsics from a JSON file, else a documented default field of view."""

from __future__ import annotations

import json
import math
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from vrmi import json_fields as fields
from vrmi.errors import VrmiError
from vrmi.limits import MAX_IMAGE_SIDE, MAX_INTRINSICS_FILE_BYTES, load_json
from vrmi.records import Intrinsics

# A typical phone or laptop camera's horizontal field of view, used when the user
# gives no calibration; every output that relies on it says so ("default-fov").
DEFAULT_HFOV_DEG = 60.0


def default_intrinsics(width: int, height: int) -> Intrinsics:
    f = (width / 2) / math.tan(math.radians(DEFAULT_HFOV_DEG) / 2)
    return Intrinsics(f, f, width / 2, height / 2, width, height, source="default-fov")


def check_intrinsics(intr: Intrinsics, where: str | Path) -> Intrinsics:
    """intr, if it can be a camera; else VrmiError naming `where`."""
    try:
        return intr.check()
    except ValueError as e:
        raise VrmiError(f"{where}: bad intrinsics, {e}") from None


def load_intrinsics(path: str | Path, width: int | None = None, height: int | None = None) -> Intrinsics:
    """Read a camera file: JSON {"fx", "fy", "cx", "cy"[, "width", "height"]}, {"K": 3x3},
    Open3D's PinholeCameraIntrinsic JSON ("intrinsic_matrix", column-major), or PCL's
    grabber XML (which stores no image size: 640x480).

    Given (width, height), a calibration made at another resolution is rescaled to it;
    without them the file must name its size. VrmiError names the file and the cause.
    """
    p = Path(path)
    try:
        if p.stat().st_size > MAX_INTRINSICS_FILE_BYTES:
            raise VrmiError(f"{p}: intrinsics file larger than {MAX_INTRINSICS_FILE_BYTES} bytes")
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise VrmiError(f"{p}: cannot read intrinsics ({getattr(e, 'strerror', None) or e})") from None
    try:
        fx, fy, cx, cy, (w0, h0) = _pcl_xml(text) if p.suffix.lower() == ".xml" else _json(text)
        w0, h0 = w0 or width, h0 or height
        if w0 is None or h0 is None:
            raise KeyError("width and height")
    except json.JSONDecodeError as e:
        raise VrmiError(f"{p}: not JSON ({e.msg} at line {e.lineno})") from None
    except (KeyError, ValueError, ET.ParseError) as e:
        raise VrmiError(f"{p}: bad intrinsics, need fx, fy, cx, cy or K or intrinsic_matrix, "
                        f"and the image size ({type(e).__name__}: {e})") from None
    intr = check_intrinsics(Intrinsics(fx, fy, cx, cy, w0, h0), p)
    if width is None or height is None or (width, height) == (w0, h0):
        return intr
    sx, sy = width / w0, height / h0
    return check_intrinsics(Intrinsics(fx * sx, fy * sy, cx * sx, cy * sy, width, height,
                                       source="file"), p)


def _json(text: str) -> tuple[float, float, float, float, tuple[int | None, int | None]]:
    """(fx, fy, cx, cy, (width or None, height or None)) from any of the JSON forms; every
    field's type checked, as JSON can hold a string or a list where a number is meant."""
    d = load_json(text, MAX_INTRINSICS_FILE_BYTES)
    if not isinstance(d, dict):
        raise ValueError(f"expected a JSON object, got {fields.show(d)}")
    if "intrinsic_matrix" in d:  # Open3D: column-major 3x3, flat
        K = fields.array(d["intrinsic_matrix"], (9,), "intrinsic_matrix").reshape(3, 3).T
    elif "K" in d:
        K = fields.array(d["K"], (3, 3), "K")
    else:
        K = np.array([[fields.number(d["fx"], "fx", -math.inf, math.inf), 0,
                       fields.number(d["cx"], "cx", -math.inf, math.inf)],
                      [0, fields.number(d["fy"], "fy", -math.inf, math.inf),
                       fields.number(d["cy"], "cy", -math.inf, math.inf)], [0, 0, 1]])
    size = tuple(None if d.get(key) is None else fields.integer(d[key], key, 1, MAX_IMAGE_SIDE)
                 for key in ("width", "height"))
    return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), (size[0], size[1])


def _pcl_xml(text: str) -> tuple[float, float, float, float, tuple[int | None, int | None]]:
    body = re.sub(r"<\?xml[^>]*\?>", "", text)  # a declaration may not sit inside <root>
    root = ET.fromstring("<root>" + body + "</root>")
    node = root.find("depth") if root.find("depth") is not None else root.find("rgb")
    if node is None:
        raise ValueError("no <depth> or <rgb> element")

    def get(tag: str) -> float:
        el = node.find(tag)
        if el is None or el.text is None:
            raise KeyError(tag)
        return float(el.text)

    # PCL's grabber files do not store the image size; they are 640x480 (Kinect/OpenNI).
    return (get("focal_length_x"), get("focal_length_y"), get("principal_point_x"),
            get("principal_point_y"), (640, 480))
