"""Recorded RGB-D sequences on disk: TUM, Redwood/Open3D and plain folders.

Every source is an iterable of RGBDFrame with a ``name`` and ``intrinsics``;
live cameras (cameras.py), stereo (stereo.py) and monocular depth
(monocular.py) follow the same shape, so the pipeline never asks where frames
came from. Layouts (see docs/reconstruction.md):

- TUM RGB-D: ``depth.txt`` and ``rgb.txt`` ("timestamp path" lines) next to
  ``depth/`` and ``rgb/``; depth 5000 counts per metre; colour matched to each
  depth image by nearest timestamp (within 20 ms).
- Redwood / Open3D: ``depth/`` and ``color/`` (or ``image/``, ``rgb/``)
  folders paired in sorted order, or by ``rgbd.match``; depth in mm.
- Plain folder: ``*depth*`` images with ``*rgb*`` / ``*color*`` partners, or
  only 16-bit depth images (depth-only cameras); unit from ``intrinsics.json``
  ("depth_unit"), PCL's ``intrinsics_frame.xml`` or the caller.

Intrinsics come from the caller, else a camera file in the folder
(``intrinsics.json``, ``camera_intrinsic.json``, ``camera.json``,
``intrinsics_frame.xml``); without either, reading fails with a clear error.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vrmi.capture import load_intrinsics
from vrmi.capture.source import open_source, sorted_images
from vrmi.errors import VrmiError
from vrmi.limits import MAX_INTRINSICS_FILE_BYTES, load_json
from vrmi.reconstruct.rgbd import RGBDFrame, depth_unit, make_frame
from vrmi.records import Intrinsics

_CAMERA_FILES = ("intrinsics.json", "camera_intrinsic.json", "camera.json", "intrinsics_frame.xml")
_COLOR_DIRS = ("color", "colour", "image", "rgb")
_COLOR_WORDS = ("rgb", "color", "colour", "image")


@dataclass(frozen=True)
class FramePaths:
    time_s: float
    depth: Path
    color: Path | None


class RecordedSequence:
    """RGB-D frames on disk, read lazily one at a time."""

    def __init__(self, name: str, layout: str, items: list[FramePaths], intrinsics: Intrinsics | None,
                 unit_m: float | None, masks: list[Path] | None = None):
        if not items:
            raise VrmiError(f"{name}: no depth images found (layout {layout})")
        if masks is not None and len(masks) != len(items):
            raise VrmiError(f"{name}: {len(masks)} hand masks for {len(items)} depth images")
        self.name = name
        self.layout = layout
        self.items = items
        self.intrinsics = intrinsics
        self.unit_m = unit_m
        self.masks = masks

    def __len__(self) -> int:
        return len(self.items)

    def __iter__(self) -> Iterator[RGBDFrame]:
        for i in range(len(self.items)):
            yield self.frame(i)

    def frame(self, i: int) -> RGBDFrame:
        item = self.items[i]
        depth = read_image(item.depth, depth=True)
        color = read_image(item.color) if item.color is not None else None
        mask = read_image(self.masks[i]) > 0 if self.masks is not None else None
        if mask is not None and mask.ndim == 3:
            mask = mask.any(axis=2)
        return make_frame(i, item.time_s, depth, self.unit_m, self.intrinsics, color, str(item.depth), mask)

    def close(self) -> None:
        pass


def read_image(path: Path, depth: bool = False) -> np.ndarray:
    """Depth as stored (uint16 / float32, (H, W)); colour as (H, W, 3) uint8 RGB."""
    flags = cv2.IMREAD_UNCHANGED if depth else cv2.IMREAD_COLOR
    img = cv2.imread(str(path), flags)
    if img is None:
        raise VrmiError(f"{path}: cannot read image (missing or not an image)")
    if depth:
        if img.ndim == 3:
            raise VrmiError(f"{path}: depth must be a single-channel 16-bit or float image, "
                            f"got {img.shape[2]} channels")
        return img
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def open_recording(
    path: str | Path,
    layout: str = "auto",
    intrinsics: Intrinsics | None = None,
    unit: str | float | None = None,
    fps: float = 30.0,
    color: str | Path | None = None,
    masks: str | Path | None = None,
) -> RecordedSequence:
    """Open a recorded sequence (a folder) or a single depth image.

    layout: "auto", "tum", "redwood" or "folder". unit: depth unit name or metres
    per count, overriding the layout's default. fps: frame rate for layouts
    without timestamps. color: colour image for a single depth image.
    masks: folder of hand-mask images, one per depth image in sorted order.
    """
    path = Path(path)
    if not path.exists():
        raise VrmiError(f"{path}: no such file or folder")
    if layout == "auto":
        layout = detect_layout(path)
    mask_list = _sorted_images(Path(masks)) if masks is not None else None
    file_unit, file_intr = _folder_camera(path if path.is_dir() else path.parent)
    intr = intrinsics or file_intr
    if layout == "tum":
        items = _tum_items(path)
        default_unit: float | None = 1.0 / 5000.0
    elif layout == "redwood":
        items = _redwood_items(path, fps)
        default_unit = 0.001
    elif layout == "folder":
        items = _folder_items(path, fps, color)
        default_unit = None
    else:
        raise VrmiError(f"{path}: unknown layout {layout!r}; use auto, tum, redwood or folder")
    if unit is not None:
        unit_m: float | None = depth_unit(unit, str(path))
    else:
        unit_m = file_unit if file_unit is not None else default_unit
    return RecordedSequence(str(path), layout, items, intr, unit_m, mask_list)


def detect_layout(path: Path) -> str:
    if path.is_file():
        return "folder"
    if (path / "depth.txt").is_file():
        return "tum"
    if (path / "depth").is_dir() and any((path / d).is_dir() for d in _COLOR_DIRS):
        return "redwood"
    return "folder"


def _sorted_images(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise VrmiError(f"{folder}: not a folder")
    return sorted_images(folder)


def _folder_camera(folder: Path) -> tuple[float | None, Intrinsics | None]:
    """(depth unit, intrinsics) from a camera file in the folder, when there is one."""
    for name in _CAMERA_FILES:
        f = folder / name
        if not f.is_file():
            continue
        intr = load_intrinsics(f)
        unit = None
        if f.suffix == ".xml":
            m = re.search(r"<z_multiplication_factor>\s*([^<\s]+)", f.read_text())
            raw = m.group(1) if m else None
        else:  # load_intrinsics has read it as JSON within the limits
            raw = load_json(f.read_bytes(), MAX_INTRINSICS_FILE_BYTES).get("depth_unit")
        unit = depth_unit(raw, str(f)) if raw is not None else None
        return unit, intr
    return None, None


def _tum_list(path: Path) -> list[tuple[float, Path]]:
    out = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            out.append((float(parts[0]), path.parent / parts[1]))
        except (ValueError, IndexError):
            raise VrmiError(f"{path}: bad line {line!r}; expected 'timestamp file'") from None
    return out


def _tum_items(root: Path) -> list[FramePaths]:
    depths = _tum_list(root / "depth.txt")
    rgbs = _tum_list(root / "rgb.txt") if (root / "rgb.txt").is_file() else []
    t_rgb = np.array([t for t, _ in rgbs])
    t0 = depths[0][0] if depths else 0.0
    items = []
    for t, d in depths:
        c = None
        if len(t_rgb):
            j = int(np.argmin(np.abs(t_rgb - t)))
            if abs(t_rgb[j] - t) <= 0.02:  # TUM's own association tolerance
                c = rgbs[j][1]
        items.append(FramePaths(t - t0, d, c))
    if rgbs and all(it.color is None for it in items):
        raise VrmiError(f"{root}: no colour image within 20 ms of any depth image")
    return items


def _redwood_items(root: Path, fps: float) -> list[FramePaths]:
    match = root / "rgbd.match"
    if match.is_file():
        pairs = []
        for line in match.read_text().splitlines():
            parts = line.split()
            if len(parts) >= 2:
                pairs.append((root / parts[0], root / parts[1]))
    else:
        cdir = next(root / d for d in _COLOR_DIRS if (root / d).is_dir())
        depths, colors = _sorted_images(root / "depth"), _sorted_images(cdir)
        if len(depths) != len(colors):
            raise VrmiError(f"{root}: {len(depths)} depth images but {len(colors)} colour images")
        pairs = list(zip(depths, colors))
    return [FramePaths(i / fps, d, c) for i, (d, c) in enumerate(pairs)]


def _folder_items(path: Path, fps: float, color: str | Path | None) -> list[FramePaths]:
    if path.is_file():
        return [FramePaths(0.0, path, Path(color) if color is not None else None)]
    images = _sorted_images(path)
    # One frame per stem: PCL ships the same depth as .png and .tiff (sorted: .png first).
    first: dict[str, Path] = {}
    for p in images:
        first.setdefault(p.stem, p)
    images = list(first.values())
    depths = [p for p in images if "depth" in p.stem.lower()]
    items = []
    if depths:
        for i, d in enumerate(depths):
            partner = None
            for word in _COLOR_WORDS:
                stem = re.sub("depth", word, d.stem, flags=re.IGNORECASE)
                for suf in (".png", ".jpg", ".jpeg", ".tiff", ".tif", ".ppm"):
                    if (path / (stem + suf)).is_file():
                        partner = path / (stem + suf)
                        break
                if partner:
                    break
            items.append(FramePaths(i / fps, d, partner))
        return items
    # No naming convention: every single-channel 16-bit/float image is a depth frame.
    for p in images:
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if img is not None and img.ndim == 2 and img.dtype in (np.uint16, np.float32):
            items.append(FramePaths(len(items) / fps, p, None))
    return items


def iter_images(path: str | Path) -> Iterator[np.ndarray]:
    """(H, W, 3) uint8 RGB images of an image file, a folder (natural sort) or a video."""
    for frame in open_source(str(path)):
        yield cv2.cvtColor(frame.image, cv2.COLOR_BGR2RGB)
