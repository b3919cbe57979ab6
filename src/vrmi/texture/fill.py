"""Filling texels no photo saw: push-pull (pull-push) interpolation.

The seen texels are averaged down an image pyramid with their confidence
as weights, then the coarse levels are pulled back up into the holes, so a
hole takes the colour of its rim near the rim and the hand's average skin
tone deep inside (Gortler et al. 1996, "The Lumigraph"). It also fills the
gutter around the UV charts, so that a viewer's bilinear and mip-mapped
lookups at a chart's edge never pick up a background colour.
"""

from __future__ import annotations

import cv2
import numpy as np


def push_pull(colour: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """colour (T, T, C) float32, weight (T, T) in [0, 1] (0: unknown) -> (T, T, C) filled."""
    levels: list[tuple[np.ndarray, np.ndarray]] = [
        (colour.astype(np.float32) * weight[..., None], weight.astype(np.float32))]
    while min(levels[-1][1].shape) > 2:
        cw, w = levels[-1]
        size = (max(w.shape[1] // 2, 1), max(w.shape[0] // 2, 1))
        levels.append((cv2.resize(cw, size, interpolation=cv2.INTER_AREA).reshape(
            size[1], size[0], -1), cv2.resize(w, size, interpolation=cv2.INTER_AREA)))
    cw, w = levels[-1]
    mean = cw.reshape(-1, cw.shape[-1]).sum(0) / max(float(w.sum()), 1e-6)
    filled = np.where(w[..., None] > 1e-6, cw / np.maximum(w, 1e-6)[..., None], mean)
    for cw, w in reversed(levels[:-1]):
        up = cv2.resize(filled, (w.shape[1], w.shape[0]), interpolation=cv2.INTER_LINEAR)
        up = up.reshape(w.shape[0], w.shape[1], -1)
        # A level's own average wherever it has enough weight, the coarser fill elsewhere.
        alpha = np.clip(w * 4, 0, 1)[..., None] if cw is not levels[0][0] else \
            np.clip(w, 0, 1)[..., None]
        own = cw / np.maximum(w, 1e-6)[..., None]
        filled = alpha * own + (1 - alpha) * up
    return filled
