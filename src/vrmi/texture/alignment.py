"""Tightening the fit against the image before a view is projected.

The keypoint fit puts the mesh within a few pixels of the hand; at the skin's
scale that is a freckle's width, so the views would disagree. The hand's
silhouette in the photo is found by GrabCut (colour models of hand and
background, initialised from the fitted mesh's own silhouette), and the
posed mesh is moved rigidly (a small rotation about its centre and a
translation, 6 DoF) so that its outline lands on the segmentation's:
Levenberg-Marquardt on the segmentation's signed distance at the outline
vertices. The refinement is kept only when it raises the overlap (IoU)
with the segmentation; otherwise the fit stands as it was.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from vrmi.texture.view import silhouette

MAX_CROP_PX = 320  # GrabCut and the distance fields run on a crop at most this long


def _project(v: np.ndarray, K: np.ndarray) -> np.ndarray:
    return v[:, :2] / np.maximum(v[:, 2:3], 1e-6) * np.diag(K)[:2] + K[:2, 2]


def segment(image: np.ndarray, prior: np.ndarray, iterations: int = 3) -> np.ndarray | None:
    """The hand's mask (H, W) uint8 by GrabCut, seeded by prior (the fitted mesh's silhouette)."""
    ys, xs = np.nonzero(prior)
    if len(xs) < 50:
        return None
    h, w = prior.shape
    pad = int(0.25 * max(xs.ptp(), ys.ptp())) + 8
    x0, y0 = max(xs.min() - pad, 0), max(ys.min() - pad, 0)
    x1, y1 = min(xs.max() + pad + 1, w), min(ys.max() + pad + 1, h)
    crop, pri = image[y0:y1, x0:x1], prior[y0:y1, x0:x1]
    s = min(1.0, MAX_CROP_PX / max(crop.shape[:2]))
    if s < 1:
        crop = cv2.resize(crop, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        pri = cv2.resize(pri, (crop.shape[1], crop.shape[0]), interpolation=cv2.INTER_NEAREST)
    k = max(3, int(round(0.06 * max(pri.shape))) | 1)
    near = cv2.dilate(pri, np.ones((k, k), np.uint8)) > 0
    core = cv2.erode(pri, np.ones((3, 3), np.uint8)) > 0
    gc = np.full(pri.shape, cv2.GC_BGD, np.uint8)
    gc[near] = cv2.GC_PR_BGD
    gc[pri > 0] = cv2.GC_PR_FGD
    bgd, fgd = np.zeros((1, 65)), np.zeros((1, 65))
    try:
        cv2.grabCut(crop, gc, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    except cv2.error:
        return None
    fg = np.isin(gc, (cv2.GC_FGD, cv2.GC_PR_FGD)).astype(np.uint8) * 255
    # Keep the component that overlaps the prior most: stray skin-coloured background goes.
    n, lab = cv2.connectedComponents(fg)
    if n > 2:
        overlap = np.bincount(lab[core], minlength=n)
        overlap[0] = 0
        fg = (lab == overlap.argmax()).astype(np.uint8) * 255
    if s < 1:
        fg = cv2.resize(fg, (x1 - x0, y1 - y0), interpolation=cv2.INTER_LINEAR)
        fg = np.where(fg > 127, 255, 0).astype(np.uint8)
    out = np.zeros_like(prior)
    out[y0:y1, x0:x1] = fg
    return out


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a > 0, b > 0
    return float((a & b).sum() / max((a | b).sum(), 1))


def _signed_distance(mask: np.ndarray) -> np.ndarray:
    """Pixels from the mask's outline, negative inside, float32."""
    m = (mask > 0).astype(np.uint8)
    return (cv2.distanceTransform(1 - m, cv2.DIST_L2, 3)
            - cv2.distanceTransform(m, cv2.DIST_L2, 3)).astype(np.float32)


def refine_vertices(vertices: np.ndarray, faces: np.ndarray, K: np.ndarray, image: np.ndarray,
                    iterations: int = 12) -> tuple[np.ndarray, np.ndarray | None]:
    """Posed vertices (V, 3) camera space -> (refined vertices, the hand's mask or None).

    The mask returned is the segmentation where it was trusted (it agrees with
    the refined silhouette), for view.py's distance-from-the-outline weight.
    """
    h, w = image.shape[:2]
    prior = silhouette(vertices, faces, K, w, h)
    seg = segment(image, prior)
    if seg is None or _iou(seg, prior) < 0.5:
        return vertices, None
    sdf = _signed_distance(seg)
    centre = vertices.mean(0)

    def moved(x: np.ndarray, v: np.ndarray) -> np.ndarray:
        return (v - centre) @ Rotation.from_rotvec(x[:3]).as_matrix().T + centre + x[3:]

    x = np.zeros(6)
    for _ in range(3):  # the outline vertices change as the mesh moves
        cur = moved(x, vertices)
        sil = silhouette(cur, faces, K, w, h)
        edge = cv2.distanceTransform((sil > 0).astype(np.uint8), cv2.DIST_L2, 3)
        px = _project(cur, K)
        inside = (px[:, 0] >= 0) & (px[:, 0] < w - 1) & (px[:, 1] >= 0) & (px[:, 1] < h - 1)
        ix = np.clip(px.astype(int), 0, [w - 1, h - 1])
        outline = np.flatnonzero(inside & (edge[ix[:, 1], ix[:, 0]] <= 1.5))
        if len(outline) < 20:
            break
        v_out = vertices[outline]

        def residual(p: np.ndarray) -> np.ndarray:
            q = _project(moved(p, v_out), K).astype(np.float32)
            r = cv2.remap(sdf, q[:, 0:1], q[:, 1:2], cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)[:, 0]
            return np.clip(r, -15, 15)  # a wrong patch of segmentation must not pull far

        lam = 1e-2
        r = residual(x)
        for _ in range(iterations):
            eps = np.array([1e-3] * 3 + [2e-4] * 3)
            jac = np.stack([(residual(x + np.eye(6)[i] * eps[i]) - r) / eps[i] for i in range(6)], 1)
            a = jac.T @ jac
            step = -np.linalg.solve(a + lam * np.diag(np.diag(a) + 1e-9), jac.T @ r)
            if np.abs(step).max() < 1e-5:  # 10 micro-rad / micrometres: far below a pixel
                break
            r_new = residual(x + step)
            if r_new @ r_new < r @ r:
                x, r, lam = x + step, r_new, lam / 3
            else:
                lam *= 8
    refined = moved(x, vertices)
    after = silhouette(refined, faces, K, w, h)
    if _iou(after, seg) <= _iou(prior, seg):
        return vertices, seg & cv2.dilate(prior, np.ones((5, 5), np.uint8))
    return refined, seg & cv2.dilate(after, np.ones((5, 5), np.uint8))
