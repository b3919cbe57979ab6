"""Per-texel fusion maths: pure functions over the arrays of views kept per texel.

A texel keeps its `k` best views (slots) side by side, in no order: raw colour,
normal, weight (0: an empty slot) and which view each slot holds. Its output
is the average of the views whose albedo luminance agrees with their weighted
median, each view's large-scale level first matched to that consensus (colour
map optimisation, Zhou & Koltun 2014). docs/texture.md, step 4, gives the
rules and what each was measured to give.

Shapes: N texels, k slots in use, M texels of one view, V views.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter

from vrmi.texture.shading import LightModel

SEEN_WEIGHT = 0.1  # a texel counts as seen from this weight up (view.py's units)
FULL_CONFIDENCE = 1.0  # weight of confidence 255: 1 px per mm head-on, away from the outline
# Each view's level is measured over the texels it saw at >= GAIN_MIN_WEIGHT, on a GAIN_GRID^2
# grid over the map, smoothed by GAIN_SIGMA cells (32 texels at 1024^2, ~9 mm of skin); where it
# saw less than GAIN_SUPPORT of weight per texel around, the correction fades out.
GAIN_MIN_WEIGHT = 0.5
GAIN_GRID = 128
GAIN_SIGMA = 4.0
GAIN_SUPPORT = 0.3
GAIN_RANGE = (0.5, 2.0)
LEVEL_CHUNK = 32  # views whose gain fields are built at once (memory: 7 x 128^2 floats each)
LUMA = np.array([0.114, 0.587, 0.299], np.float32)  # BGR


def confidence(weight: np.ndarray) -> np.ndarray:
    """weight (...,) -> (...,) uint8: 255 at FULL_CONFIDENCE or more, linear down to 0."""
    return np.rint(np.clip(weight / FULL_CONFIDENCE, 0, 1) * 255).astype(np.uint8)


def weakest_slots(slot_weight: np.ndarray, weight: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where one view's texels replace a kept view: the weakest slot, if the new weight beats it.

    slot_weight: (M, k) the weights kept at the view's texels; weight: (M,) the view's.
    Returns (rows (U,) into the view's texels, slots (U,)); an earlier view wins a tie.
    """
    weakest = slot_weight.argmin(1)
    rows = np.flatnonzero(weight > slot_weight[np.arange(len(weight)), weakest])
    return rows, weakest[rows]


def weighted_median(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Per column of values (K, N), the weighted median (weights (K, N), 0: left out; inf if
    none): the smallest value with at least half the column's weight at or below it."""
    # 1. Sort each column, and cumulate the weights in that order; a column as a contiguous row
    #    (K short): sorting and gathering along rows takes half the time of strided columns.
    vt, wt = np.ascontiguousarray(values.T), np.ascontiguousarray(weights.T)
    order = np.argsort(vt, axis=1, kind="stable")
    v = np.take_along_axis(vt, order, 1)
    below = np.cumsum(np.take_along_axis(wt, order, 1), axis=1)
    total = below[:, -1]
    # 2. The first sorted value whose cumulated weight reaches half: one with weight of its own.
    first = np.argmax(below >= 0.5 * total[:, None], axis=1)
    out = v[np.arange(len(v)), first]
    return np.where(total > 0, out, np.inf).astype(values.dtype, copy=False)


def agreeing_mean(albedo: np.ndarray, weight: np.ndarray, agree: float,
                  sharpen: float) -> np.ndarray:
    """The average of the views that agree with the consensus.

    albedo: (N, k, 3) per slot; weight: (k, N) per slot, 0 empty; agree: grey levels of
    luminance a view may lie from the weighted median; sharpen: the exponent of w / w_best.
    Returns (N, 3) float32, 0 where no view saw.
    """
    # 1. The consensus: the weighted median of the views' luminance.
    seen = weight > 0
    lum = np.ascontiguousarray((albedo @ LUMA).T)
    median = weighted_median(lum, weight * seen)
    # 2. Weights (w / w_best)^sharpen, 0 for the views outside the agreement band; the median is
    #    one of the views, so at least that one agrees wherever a view saw.
    w = (weight / np.maximum(weight.max(0), 1e-9)) ** np.float32(sharpen)
    w *= seen & (np.abs(lum - median) <= agree)
    # 3. The weighted mean of the agreeing views.
    w = w.T
    return np.einsum("nk,nkc->nc", w, albedo) / np.maximum(w.sum(1), 1e-9)[:, None]


def gain_field(key: np.ndarray, w: np.ndarray, consensus: np.ndarray, own: np.ndarray,
               views: int, per_cell: float) -> np.ndarray:
    """Each view's smooth gain towards the consensus, per grid cell and colour channel.

    key: (M,) view * GAIN_GRID^2 + cell of each sample; w: (M,) its weight; consensus: (M, 3)
    the consensus albedo there; own: (M, 3) the view's albedo there; views: V; per_cell: texels
    per grid cell. Returns (V * GAIN_GRID^2, 3) float32 gains within GAIN_RANGE, faded to 1
    where the view's weight is thin.
    """
    # 1. Per (view, cell): the weight and the weighted sums of both albedos.
    size = views * GAIN_GRID * GAIN_GRID
    sums = np.empty((7, size))
    sums[0] = np.bincount(key, w, size)
    for c in range(3):
        sums[1 + c] = np.bincount(key, w * consensus[:, c], size)
        sums[4 + c] = np.bincount(key, w * own[:, c], size)
    # 2. Smoothed over the grid, each view on its own.
    grids = gaussian_filter(sums.reshape(7, views, GAIN_GRID, GAIN_GRID),
                            (0, 0, GAIN_SIGMA, GAIN_SIGMA), mode="constant")
    # 3. Their ratio, faded to 1 by the support.
    support = np.clip(grids[0] / (GAIN_SUPPORT * per_cell), 0, 1)
    ratio = np.clip(grids[1:4] / np.maximum(grids[4:7], 1e-6), *GAIN_RANGE)
    return (1 + (ratio - 1) * support).reshape(3, -1).T.astype(np.float32)


def match_levels(albedo: np.ndarray, consensus: np.ndarray, weight: np.ndarray,
                 view: np.ndarray, cell: np.ndarray, size: int,
                 chunk: int = LEVEL_CHUNK) -> None:
    """Scale each view's albedo by a smooth gain field that brings its large-scale level to the
    consensus, per colour channel; in place, as the albedo of all slots is large (~77 MB at
    1024^2).

    albedo: (N, k, 3) float32 per slot, scaled in place; consensus: (N, 3); weight: (k, N) per
    slot; view: (N, k) uint16 which view a slot holds; cell: (N,) each texel's GAIN_GRID^2 grid
    cell; size: the atlas's side T; chunk: views whose gain fields are built at once.
    The gain is measured over the texels a view saw at GAIN_MIN_WEIGHT or more; a view that saw
    none so well keeps its level.
    """
    # 1. Flat per-slot arrays: slot s of texel t is row t * k + s.
    k = albedo.shape[1]
    flat = albedo.reshape(-1, 3)
    ids = view[:, :k].ravel()
    w_all = weight.T.ravel()
    used = w_all >= GAIN_MIN_WEIGHT
    cells = GAIN_GRID * GAIN_GRID
    per_cell = (size / GAIN_GRID) ** 2
    # 2. The views that saw something well, numbered 0.. (-1: the others).
    present = np.flatnonzero(np.bincount(ids[used], minlength=1))
    local = np.full(int(ids.max()) + 1, -1, np.int32)
    local[present] = np.arange(len(present))
    slot_view = local[ids]
    slot_cell = np.repeat(cell, k)
    # 3. Per group of views: the gain fields from their well-seen slots, applied to all theirs.
    for first in range(0, len(present), chunk):
        views = min(chunk, len(present) - first)
        at: slice | np.ndarray
        if views == len(present):
            # One group (the usual case): all slots at once, those of no view that saw well at a
            # last gain of exactly 1; a quarter faster than picking slots out and back in.
            at = slice(None)
            key = np.where(slot_view >= 0, slot_view * cells + slot_cell, views * cells)
        else:
            at = np.flatnonzero((slot_view >= first) & (slot_view < first + views))
            key = (slot_view[at] - first) * cells + slot_cell[at]
        good = used[at]
        pick = np.flatnonzero(good) if isinstance(at, slice) else at[good]
        gains = gain_field(key[good], w_all[pick].astype(np.float64), consensus[pick // k],
                           flat[pick], views, per_cell)
        flat[at] *= np.vstack([gains, np.ones((1, 3), np.float32)])[key]


def fused_albedo(colour: np.ndarray, normal: np.ndarray, weight: np.ndarray, view: np.ndarray,
                 cell: np.ndarray, size: int, light: LightModel, views: int, agree: float,
                 sharpen: float) -> np.ndarray:
    """The texels' fused albedo.

    colour: (N, k, 3) float16 as seen, per slot; normal: (N, k, 3) float16 camera space;
    weight: (N, k) float32, 0 empty; view: (N, k) uint16 which view a slot holds; cell: (N,)
    each texel's level grid cell (match_levels); size: the atlas's side T; light: the
    session's lighting; views: how many views were merged, at least 1 (k is at most that);
    agree, sharpen: as for agreeing_mean. Returns (N, 3) float32.
    """
    n = weight.shape[0]
    # 1. Only the slots in use, weights one row per slot.
    k = min(weight.shape[1], views)
    slot_weight = np.ascontiguousarray(weight[:, :k].T)
    # 2. Each slot delit (float32); an empty slot has colour 0, albedo 0.
    albedo = light.albedo(colour[:, :k].reshape(-1, 3).astype(np.float32),
                          normal[:, :k].reshape(-1, 3).astype(np.float32)).reshape(n, k, 3)
    # 3. A first consensus of the agreeing views.
    consensus = agreeing_mean(albedo, slot_weight, agree, sharpen)
    if views < 2:
        return consensus
    # 4. Each view's level matched to it, then the agreeing mean again.
    match_levels(albedo, consensus, slot_weight, view, cell, size)
    return agreeing_mean(albedo, slot_weight, agree, sharpen)
