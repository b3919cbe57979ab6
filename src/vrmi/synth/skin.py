"""Procedural skin and backgrounds for the synthetic sample (no shipped assets)."""

from __future__ import annotations

import cv2
import numpy as np


def _smooth_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """(size, size) noise in [-1, 1] with features about size/cells across."""
    coarse = rng.uniform(-1, 1, (cells, cells)).astype(np.float32)
    return cv2.resize(coarse, (size, size), interpolation=cv2.INTER_CUBIC)


def skin_texture(size: int = 1024, seed: int = 0) -> np.ndarray:
    """A skin texture (size, size, 3) uint8 BGR with tone variation, pores,
    freckles of 2-3 mm and a few thin creases: detail a texture must keep."""
    rng = np.random.default_rng(seed)
    base = np.array([150, 175, 218], dtype=np.float32)  # light skin, BGR
    tone = 10 * _smooth_noise(rng, size, 6) + 5 * _smooth_noise(rng, size, 24)
    img = base + tone[..., None] * np.array([0.8, 1.0, 0.6], dtype=np.float32)
    img += rng.normal(0, 3.0, (size, size, 1)).astype(np.float32)  # pores
    img = np.clip(img, 0, 255).astype(np.uint8)
    for _ in range(60):  # freckles
        c = tuple(int(x) for x in rng.integers(0, size, 2))
        colour = tuple(int(x) for x in base * rng.uniform(0.55, 0.75))
        cv2.circle(img, c, int(rng.integers(2, 5) * size / 1024), colour, -1, cv2.LINE_AA)
    for _ in range(12):  # creases
        p = rng.integers(0, size, 2)
        q = p + rng.integers(-size // 6, size // 6, 2)
        colour = tuple(int(x) for x in base * 0.78)
        cv2.line(img, tuple(int(x) for x in p), tuple(int(x) for x in q), colour, 1, cv2.LINE_AA)
    return img


def background(width: int, height: int, seed: int = 0) -> np.ndarray:
    """A blurred, room-like background (height, width, 3) uint8 BGR."""
    rng = np.random.default_rng(seed + 1)
    y = np.linspace(0, 1, height, dtype=np.float32)[:, None, None]
    img = (95 + 50 * y) * np.ones((1, width, 3), np.float32) * np.array([1.0, 0.97, 0.92])
    for _ in range(14):
        x0, y0 = rng.integers(0, width), rng.integers(0, height)
        w, h = rng.integers(40, 220), rng.integers(40, 220)
        colour = rng.uniform(60, 200, 3)
        cv2.rectangle(img, (int(x0), int(y0)), (int(x0 + w), int(y0 + h)), colour.tolist(), -1)
    img = cv2.GaussianBlur(img, (0, 0), 6)
    return np.clip(img, 0, 255).astype(np.uint8)
