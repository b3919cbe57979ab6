"""Texture figures: PSNR, MSE, SSIM over a mask, detail contrast, and re-rendering.

All on the 0-255 scale, so MSE compares with the figures of earlier systems.
"""

from __future__ import annotations

import cv2
import numpy as np


def mse(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """Mean squared error over mask's pixels and all channels."""
    d = a.astype(np.float64)[mask] - b.astype(np.float64)[mask]
    return float((d ** 2).mean())


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    return float(10 * np.log10(255.0 ** 2 / max(mse(a, b, mask), 1e-12)))


def exposure_matched(estimate: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """estimate scaled by one least-squares gain per channel onto truth over mask.

    An albedo from photos is known up to the light's intensity (shading.py);
    this takes out that one unknown per channel, and nothing local.
    """
    e = estimate.astype(np.float64)
    t = truth.astype(np.float64)
    g = (e[mask] * t[mask]).sum(0) / np.maximum((e[mask] ** 2).sum(0), 1e-9)
    return np.clip(e * g, 0, 255)


def ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """Mean SSIM (Wang et al. 2004; Gaussian window, sigma 1.5) of the grey images over mask."""
    def grey(x):
        x = x.astype(np.float32)
        return cv2.cvtColor(x, cv2.COLOR_BGR2GRAY) if x.ndim == 3 else x

    x, y = grey(a), grey(b)
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2

    def blur(z):
        return cv2.GaussianBlur(z, (11, 11), 1.5)

    mx, my = blur(x), blur(y)
    vx, vy, cxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
    # Windows that reach out of the mask compare against what lies outside it.
    inner = cv2.erode(mask.astype(np.uint8), np.ones((11, 11), np.uint8)) > 0
    return float(s[inner if inner.any() else mask].mean())


def detail_contrast(estimate: np.ndarray, truth: np.ndarray, centres: np.ndarray,
                    radius: float) -> np.ndarray:
    """Per detail, the share of its contrast kept: (ring - spot) in estimate over the same in truth.

    centres: (S, 2) texel (x, y); radius: spot radius, texels. 1 = kept, 0 = gone.
    """
    ge = cv2.cvtColor(estimate, cv2.COLOR_BGR2GRAY).astype(np.float64)
    gt = cv2.cvtColor(truth, cv2.COLOR_BGR2GRAY).astype(np.float64)
    out = []
    r_in, r_out = radius * 0.6, radius * 2.5
    for cx, cy in centres:
        x0, x1 = int(cx - r_out - 1), int(cx + r_out + 2)
        y0, y1 = int(cy - r_out - 1), int(cy + r_out + 2)
        yy, xx = np.mgrid[y0:y1, x0:x1]
        d = np.hypot(xx - cx, yy - cy)
        spot, ring = d <= r_in, (d >= radius * 1.6) & (d <= r_out)
        te = ge[y0:y1, x0:x1]
        tt = gt[y0:y1, x0:x1]
        true_c = tt[ring].mean() - tt[spot].mean()
        out.append((te[ring].mean() - te[spot].mean()) / max(true_c, 1e-6))
    return np.asarray(out)


def render(K: np.ndarray, width: int, height: int, vertices: np.ndarray, faces: np.ndarray,
           uvs: np.ndarray, texture: np.ndarray, light) -> tuple[np.ndarray, np.ndarray]:
    """The textured, posed model lit by a fitted LightModel (shading.py): (image (H, W, 3) uint8
    BGR, mask (H, W) bool)."""
    from vrmi.render import RayCaster
    from vrmi.render.raycast import sample_texture, vertex_normals

    raster = RayCaster(K, width, height).cast(vertices, faces)
    m = raster.mask
    albedo = sample_texture(texture, raster.interpolate(faces, uvs))
    n = raster.interpolate(faces, vertex_normals(vertices, faces))
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-9)
    out = np.zeros((height, width, 3), np.float32)
    out[m] = light.colour(albedo[m], n[m])
    return np.clip(out, 0, 255).astype(np.uint8), m
