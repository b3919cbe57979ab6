"""The texture as it travels: lossy WebP, confidence in its alpha, within a byte budget.

Sessions keep the texture lossless (PNG, vrmi.texture.formats); a 1024² PNG is
~1.6 MB, too much to push between pose frames. WebP rather than JPEG because it
carries the per-texel confidence as an alpha channel in the same file (the
page's "texture confidence" view reads it), and at equal size it looks better.
"""

from __future__ import annotations

import numpy as np

from vrmi.errors import VrmiError
from vrmi.recording import Session
from vrmi.texture import formats

MAX_TEXTURE_BYTES = 300_000  # issue 3's budget for a 1024² texture
QUALITIES = (92, 90, 85, 80, 75, 70, 60, 50, 40, 30)


def transmission_texture(bgr: np.ndarray, confidence: np.ndarray | None = None,
                         max_bytes: int = MAX_TEXTURE_BYTES) -> tuple[bytes, int]:
    """(H, W, 3) uint8 BGR and optional (H, W) uint8 confidence -> (WebP bytes, quality):
    the highest quality within max_bytes, or the lowest tried if none fits."""
    if bgr.ndim != 3 or bgr.shape[2] != 3:
        raise VrmiError(f"texture: {bgr.shape} is not a BGR image")
    image = bgr
    if confidence is not None:
        if confidence.shape != bgr.shape[:2]:
            raise VrmiError(f"texture confidence {confidence.shape} does not match the texture "
                            f"{bgr.shape[:2]}")
        image = np.dstack([bgr, confidence])
    return formats.best_within(image, "webp", max_bytes, QUALITIES)


def texture_from_file(data: bytes) -> tuple[np.ndarray, np.ndarray | None]:
    """An image file's bytes -> (BGR, confidence from its alpha or None)."""
    img = formats.decode(data)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.dtype != np.uint8:
        raise VrmiError(f"texture: {img.dtype} pixels, 8-bit expected")
    return (img[..., :3], img[..., 3]) if img.shape[2] == 4 else (img, None)


def session_texture(session: Session) -> tuple[bytes, int] | None:
    """A session's newest texture (and its confidence channel, when there) for the wire."""
    textures = session.blobs(formats.TEXTURE)
    if not textures:
        return None
    bgr, alpha = texture_from_file(textures[-1][2])
    confidences = session.blobs(formats.CONFIDENCE)
    if confidences:
        conf = formats.decode(confidences[-1][2])
        alpha = conf if conf.ndim == 2 else conf[..., 0]
    return transmission_texture(bgr, alpha)
