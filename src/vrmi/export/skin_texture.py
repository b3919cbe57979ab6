"""A neutral skin-tone base colour texture, generated procedurally (no assets)."""

from __future__ import annotations

import io

import numpy as np

# A light-medium skin tone in sRGB, chosen to read as "skin" without claiming
# to be anyone's: the GLB viewer shows shape and motion, not complexion.
SKIN_RGB: tuple[int, int, int] = (224, 178, 152)


def neutral_skin_png(size: int = 512, seed: int = 0) -> bytes:
    """A size x size PNG: plain skin tone with a little low-frequency variation.

    The variation (a few percent of brightness and redness, a handful of blobs
    across the image) keeps a rendered hand from looking like flat plastic
    while staying faint enough that UV seams do not show. Deterministic for a
    given size and seed.
    """
    from PIL import Image

    if int(size) != size or not 4 <= size <= 8192:
        raise ValueError(f"texture size must be an integer in [4, 8192], not {size!r}")
    size = int(size)
    rng = np.random.default_rng(seed)
    # Smooth noise: a coarse random grid upsampled bicubically, two octaves.
    noise = np.zeros((size, size), dtype=np.float64)
    for cells, amp in ((4, 1.0), (9, 0.5)):
        grid = rng.standard_normal((cells, cells)).astype(np.float32)
        img = Image.fromarray(grid).resize((size, size), Image.Resampling.BICUBIC)
        noise += amp * np.asarray(img, dtype=np.float64)
    noise /= max(float(np.abs(noise).max()), 1e-9)  # in [-1, 1]
    redness = np.asarray(
        Image.fromarray(rng.standard_normal((5, 5)).astype(np.float32)).resize(
            (size, size), Image.Resampling.BICUBIC
        ),
        dtype=np.float64,
    )
    redness /= max(float(np.abs(redness).max()), 1e-9)
    base = np.asarray(SKIN_RGB, dtype=np.float64)
    rgb = base * (1.0 + 0.035 * noise[..., None])  # +-3.5 % brightness
    rgb += 6.0 * redness[..., None] * np.array([1.0, -0.4, -0.4])  # faint flush
    out = np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(out).save(buf, format="PNG", optimize=True)
    return buf.getvalue()
