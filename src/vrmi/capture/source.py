"""Frame sources: a video file, a folder of images, one image, a webcam index."""

from __future__ import annotations

import io
import math
import re
import struct
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

from vrmi.errors import VrmiError
from vrmi.limits import MAX_IMAGE_FILE_BYTES, MAX_IMAGE_PIXELS

# .pgm/.ppm/.exr: the depth and colour formats RGB-D datasets use (vrmi.reconstruct).
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm", ".exr"}


@dataclass(frozen=True)
class Frame:
    index: int
    time_s: float  # from the first frame
    image: np.ndarray  # (H, W, 3) uint8 BGR


class FrameSource:
    """An iterable of Frames with a known size; fps is 0 for still images."""

    def __init__(self, name: str, frames: Iterator[Frame], width: int, height: int,
                 fps: float, count: int | None):
        self.name, self._frames = name, frames
        self.width, self.height, self.fps, self.count = width, height, fps, count

    def __iter__(self) -> Iterator[Frame]:
        return self._frames


def _video(path: Path) -> FrameSource:
    cap = cv2.VideoCapture(str(path))
    ok, first = cap.read() if cap.isOpened() else (False, None)
    if not ok or first is None:
        raise VrmiError(f"{path}: not a video or image OpenCV can read")
    fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) or None

    def frames() -> Iterator[Frame]:
        image, i, t = first, 0, 0.0
        origin_ms = cap.get(cv2.CAP_PROP_POS_MSEC)
        while image is not None:
            yield Frame(i, t, image)
            ok, image = cap.read()
            i += 1
            if not ok:
                break
            t = _next_time(t, cap.get(cv2.CAP_PROP_POS_MSEC) - origin_ms, fps)
        cap.release()

    return FrameSource(str(path), frames(), first.shape[1], first.shape[0], fps, count)


def _next_time(last_s: float, container_ms: float, fps: float) -> float:
    """A frame's time from the container's timestamp: a phone's or a browser's recording
    (MediaRecorder WebM) has a variable rate, where index / fps drifts by a tenth of a second
    in two. A container that gives none (or one not after the last frame's): one frame on."""
    t = container_ms / 1000.0
    return t if math.isfinite(t) and t > last_s else last_s + 1.0 / fps


def read_image(path: str | Path, *, whole: bool = False) -> np.ndarray:
    """An image file as (H, W, 3) uint8 BGR; VrmiError naming it and the cause otherwise.

    The size its header declares is checked before it is decoded (a small file can declare
    gigapixels). whole: also refuse a file cut off, which OpenCV decodes with grey rows.
    """
    p = Path(path)
    try:
        if p.stat().st_size > MAX_IMAGE_FILE_BYTES:
            raise VrmiError(f"{p}: image file larger than {MAX_IMAGE_FILE_BYTES} bytes")
        data = p.read_bytes()
    except FileNotFoundError:
        raise VrmiError(f"{p}: no such file") from None
    except OSError as e:
        raise VrmiError(f"{p}: cannot read the image ({e.strerror or e})") from None
    check_image_header(p, data, whole)
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    except cv2.error as e:  # OpenCV's own size limit, for formats only it reads (EXR)
        raise VrmiError(f"{p}: not an image OpenCV can read ({str(e).strip()[-80:]})") from None
    if image is None:
        raise VrmiError(f"{p}: not an image OpenCV can read")
    return image


EXR_MAGIC = b"v/1\x01"  # the one format of IMAGE_SUFFIXES that only OpenCV reads
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _check_png_chunks(path: str | Path, data: bytes) -> None:
    """VrmiError unless each PNG chunk's declared length fits in data: OpenCV allocates what
    an IDAT chunk declares (an 8x8 image of 163 bytes could ask for 4 GB)."""
    pos = len(PNG_MAGIC)
    while pos + 8 <= len(data):
        length, kind = struct.unpack_from(">I4s", data, pos)
        if length > len(data) - pos - 12:  # the chunk, its 8-byte head and 4-byte CRC
            raise VrmiError(f"{path}: damaged image, cannot decode it (a PNG {kind!r} chunk "
                            "longer than the file)")
        if kind == b"IEND":
            return
        pos += 12 + length


def check_image_header(path: str | Path, data: bytes, whole: bool = False) -> None:
    """VrmiError naming path unless data is an image of at most MAX_IMAGE_PIXELS. Pillow reads
    the header alone: the size, before anything is decoded; whole decodes it too (a JPEG at
    1/8 scale), as Pillow, unlike OpenCV, refuses a file cut off."""
    if not data:
        raise VrmiError(f"{path}: not an image (empty)")
    if data.startswith(PNG_MAGIC):
        _check_png_chunks(path, data)
    try:
        # Pillow warns past its own 89-megapixel limit, which the check below, stricter, turns
        # into the one error (no second line on stderr); catch_warnings restores the filters.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(data)) as image:
                width, height = image.size
                if width * height > MAX_IMAGE_PIXELS:
                    raise VrmiError(f"{path}: image too large ({width}x{height}; at most "
                                    f"{MAX_IMAGE_PIXELS} pixels)")
                if whole:
                    image.draft(image.mode, (1, 1))
                    image.load()
    except UnidentifiedImageError:
        if data.startswith(EXR_MAGIC):
            return  # OpenCV's own limit (2**30 pixels) applies
        # A PNG cut after its first chunk's length is unidentified here, and OpenCV would
        # allocate whatever that length claims.
        raise VrmiError(f"{path}: not an image vrmi reads (or its header is damaged)") from None
    except VrmiError:
        raise
    except Image.DecompressionBombError:  # Pillow's, past twice its limit, before the size
        raise VrmiError(f"{path}: image too large (at most {MAX_IMAGE_PIXELS} pixels)") from None
    # Pillow's parsers raise many types on a damaged file: OSError when it is cut off,
    # SyntaxError, struct.error, ValueError...
    except Exception as e:
        raise VrmiError(f"{path}: damaged image, cannot decode it "
                        f"({type(e).__name__}: {str(e)[:80]})") from None


def _images(paths: list[Path], name: str) -> FrameSource:
    first = read_image(paths[0])

    def frames() -> Iterator[Frame]:
        for i, p in enumerate(paths):
            image = first if i == 0 else read_image(p)
            if image.shape != first.shape:
                raise VrmiError(f"{p}: size {image.shape[1]}x{image.shape[0]} differs from "
                                f"the first image's {first.shape[1]}x{first.shape[0]}")
            yield Frame(i, float(i), image)

    return FrameSource(name, frames(), first.shape[1], first.shape[0], 0.0, len(paths))


def _webcam(index: int) -> FrameSource:
    cap = cv2.VideoCapture(index)
    ok, first = cap.read() if cap.isOpened() else (False, None)
    if not ok or first is None:
        raise VrmiError(f"webcam {index}: not connected or cannot be opened")
    fps = cap.get(cv2.CAP_PROP_FPS) or 30.0

    def frames() -> Iterator[Frame]:
        start, image, i = time.monotonic(), first, 0
        while image is not None:
            yield Frame(i, time.monotonic() - start, image)
            ok, image = cap.read()
            i += 1
            if not ok:
                break
        cap.release()

    return FrameSource(f"webcam {index}", frames(), first.shape[1], first.shape[0], fps, None)


def sorted_images(folder: Path) -> list[Path]:
    """The images in a folder in natural order (img2 before img10)."""
    def key(p: Path) -> list:
        return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]

    return sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=key)


def open_source(spec: str | int) -> FrameSource:
    """A webcam index ("0"), an image folder, one image, or a video file."""
    if isinstance(spec, int) or str(spec).isdigit():
        return _webcam(int(spec))
    path = Path(spec)
    if not path.exists():
        raise VrmiError(f"{path}: no such file or folder")
    if path.is_dir():
        images = sorted_images(path)
        if not images:
            raise VrmiError(f"{path}: folder holds no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
        return _images(images, str(path))
    if path.suffix.lower() in IMAGE_SUFFIXES:
        return _images([path], str(path))
    return _video(path)
