"""Texture files and session channels.

Channels (docs/texture.md):
  /vrmi/texture             the fused texture, PNG (lossless), BGR in the model's UV layout;
                            meta {format, size, coverage {palm, back, total}, method, ...}
  /vrmi/texture_confidence  PNG, 8-bit grey, same layout: 0 = filled in, 255 = seen well
  /vrmi/texture_keyframe    one per key frame: what that frame saw, WebP with alpha
                            (alpha = confidence, 0 = not seen), at the key frame's time
The GLB exporter embeds the last /vrmi/texture blob.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

import cv2
import numpy as np

from vrmi.capture import check_image_header
from vrmi.errors import VrmiError

TEXTURE = "/vrmi/texture"
CONFIDENCE = "/vrmi/texture_confidence"
KEYFRAME = "/vrmi/texture_keyframe"


def encode(image: np.ndarray, fmt: str, quality: int = 90) -> bytes:
    """(H, W, 3|4) or (H, W) uint8 -> PNG, JPEG or WebP bytes."""
    params = {"png": [cv2.IMWRITE_PNG_COMPRESSION, 6],
              "jpeg": [cv2.IMWRITE_JPEG_QUALITY, quality, cv2.IMWRITE_JPEG_OPTIMIZE, 1],
              "webp": [cv2.IMWRITE_WEBP_QUALITY, quality]}[fmt]
    ok, buf = cv2.imencode({"png": ".png", "jpeg": ".jpg", "webp": ".webp"}[fmt], image, params)
    if not ok:
        raise VrmiError(f"cannot encode a {image.shape} texture as {fmt}")
    return buf.tobytes()


JPEG_QUALITIES = (95, 92, 90, 85, 80, 75, 70, 60, 50)


def best_within(image: np.ndarray, fmt: str, max_bytes: int,
                qualities: Sequence[int] = JPEG_QUALITIES) -> tuple[bytes, int]:
    """The highest-quality encoding of image within max_bytes. Returns (bytes, quality).

    fmt: "jpeg" or "webp". Qualities are tried from the highest down; when none fits, the
    lowest one's bytes are returned (the caller decides whether over budget is an error).
    """
    if fmt not in ("jpeg", "webp"):
        raise VrmiError(f"best_within: {fmt!r} has no quality setting (jpeg or webp)")
    order = sorted({int(q) for q in qualities}, reverse=True)
    if not order:
        raise VrmiError("best_within: no qualities to try")
    data, q = b"", order[0]
    for q in order:
        data = encode(image, fmt, q)
        if len(data) <= max_bytes:
            break
    return data, q


def compact_jpeg(texture: np.ndarray, max_bytes: int = 300_000) -> tuple[bytes, int]:
    """The best-quality JPEG of texture within max_bytes, for transmission. Returns (bytes, quality)."""
    return best_within(texture, "jpeg", max_bytes, JPEG_QUALITIES)


def decode(data: bytes, what: str = "texture") -> np.ndarray:
    """PNG / JPEG / WebP bytes -> uint8 image with its channels (BGR, BGRA or grey).
    VrmiError naming what, before decoding, for bytes that are no image or declare too many
    pixels (capture.check_image_header)."""
    check_image_header(what, data)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise VrmiError(f"{what}: not an image OpenCV can decode")
    return img


KEYFRAME_QUALITY = 90  # the partials' WebP quality


def keyframe_blob(time_s: float, image: np.ndarray, meta: dict) -> tuple[float, bytes, dict]:
    """One key frame's partial, (T, T, 4) BGRA, as its session blob: (time_s, WebP, meta
    with the format and size)."""
    return (time_s, encode(image, "webp", KEYFRAME_QUALITY),
            {"format": "webp", "size": image.shape[0], **meta})


def write_session_blobs(writer, texture: np.ndarray, confidence: np.ndarray, meta: dict,
                        keyframes: Iterable[tuple[float, bytes, dict]], time_s: float) -> None:
    """Write the texture channels to an open SessionWriter.

    keyframes: the partials as keyframe_blob gives them.
    """
    for t, data, m in keyframes:
        writer.write_blob(KEYFRAME, t, data, m)
    writer.write_blob(CONFIDENCE, time_s, encode(confidence, "png"),
                      {"format": "png", "size": confidence.shape[0]})
    writer.write_blob(TEXTURE, time_s, encode(texture, "png"),
                      {"format": "png", "size": texture.shape[0], **meta})


def write_folder(folder: str | Path, texture: np.ndarray, confidence: np.ndarray,
                 report: dict, jpeg: tuple[bytes, int] | None = None) -> dict[str, Path]:
    """texture.png, texture_confidence.png, texture.jpg (compact) and texture.json in folder.

    jpeg: compact_jpeg(texture) when the caller already has it (it is not encoded again).

    Everything is encoded before the first file is written, and each file
    appears whole (write_atomic) or not at all.
    """
    import json

    from vrmi.files import write_atomic

    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise VrmiError(f"{folder}: not a folder")
    jpeg_bytes, q = compact_jpeg(texture) if jpeg is None else jpeg
    report = {**report, "jpeg_bytes": len(jpeg_bytes), "jpeg_quality": q}
    files = {"texture.png": encode(texture, "png"),
             "texture_confidence.png": encode(confidence, "png"),
             "texture.jpg": jpeg_bytes,
             "texture.json": (json.dumps(report, indent=2) + "\n").encode()}
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    for name, data in files.items():
        write_atomic(folder / name, data)
        out[name] = folder / name
    return out
