"""The texture as it travels: WebP within the byte budget, confidence as alpha."""

from __future__ import annotations

import numpy as np
import pytest

from vrmi.errors import VrmiError
from vrmi.pipeline.transmission import QUALITIES, texture_from_file, transmission_texture
from vrmi.texture import formats


def grainy(size=512, sigma=20.0):
    rng = np.random.default_rng(1)
    return np.clip(rng.normal(128, sigma, (size, size, 3)), 0, 255).astype(np.uint8)


def test_quality_steps_down_until_the_budget_fits():
    img = grainy()
    best, q_best = transmission_texture(img, max_bytes=10_000_000)
    small, q_small = transmission_texture(img, max_bytes=len(best) // 3)
    assert q_best == QUALITIES[0] and q_small < q_best and len(small) <= len(best) // 3
    # Nothing fits: the smallest one tried is sent rather than nothing.
    tiny, q = transmission_texture(img, max_bytes=10)
    assert q == QUALITIES[-1] and tiny[8:12] == b"WEBP"


def test_png_alpha_becomes_the_webp_alpha():
    img = grainy(256, 4.0)
    conf = np.tile(np.linspace(0, 255, 256).astype(np.uint8), (256, 1))
    bgr, alpha = texture_from_file(formats.encode(np.dstack([img, conf]), "png"))
    assert np.array_equal(bgr, img) and np.array_equal(alpha, conf)
    data, _ = transmission_texture(bgr, alpha)
    back = formats.decode(data)
    assert back.shape == (256, 256, 4) and np.abs(back[..., 3].astype(int) - conf).max() <= 2
    assert texture_from_file(formats.encode(img, "png"))[1] is None


def test_bad_textures_are_refused():
    with pytest.raises(VrmiError, match="does not match"):
        transmission_texture(grainy(64), np.zeros((32, 32), np.uint8))
    with pytest.raises(VrmiError, match="decode"):
        texture_from_file(b"\x89PNG\r\n\x1a\nnot really")
