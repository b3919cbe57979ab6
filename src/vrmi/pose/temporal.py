"""Offline: the poses of a whole recording fitted jointly over time.

The per-frame fit (fit.py) sees one frame's detections, and MediaPipe's keypoints shake by
a pixel or so from frame to frame: the fit passed that on, and the causal One Euro filter
that calms it lags behind the hand. Once a recording is complete, every frame is solved at
once, with the recording's one shape:

    min  sum_i |fit.py's terms at frame i|^2                        (frames with a detection)
       + w_acc^2 sum_i |acceleration of the 21 keypoints at i|^2    (m/s^2: the motion prior)
       + w_dof^2 sum_i |acceleration of the 22 finger angles|^2     (rad/s^2: what no keypoint shows)

within the joint limits, the reprojection under a Huber loss (a swapped fingertip in one
frame is outvoted by its neighbours instead of bending the pose). The motion prior ties a
frame to two neighbours on each side, so the normal equations are banded (3 x 28 wide) and a
projected Levenberg-Marquardt step is one banded Cholesky solve (compiled): linear in the recording's
length. A frame borrows evidence from the frames after it as much as from those before, so
there is no lag. Lost frames between two tracked ones at most max_gap_s apart have no data
term: the motion prior fills them, and they are marked as filled; longer gaps and the
recording's ends stay lost.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.spatial.transform import Rotation, Slerp

from vrmi.pose.fit import PoseFitter

DEFAULT_DT = 1 / 30  # seconds between frames whose times do not increase (an image folder)


@dataclass(frozen=True)
class TemporalWeights:
    # bench/pose.py's two samples and bench/clinical.py (4 s clips): at 1, 2.8x / 5x the true
    # jitter, clinical angle error 7.7 degrees (per frame 7.9), tapping amplitude 44 % short
    # (33 %); at 3, 1.7x / 2.7x but 8.3 degrees and 64 % short: a Gaussian motion prior flattens
    # fast taps, so the clinical figures chose 1; 10 over-smoothed the mesh too (+0.7 px).
    accel: float = 1.0  # px-equivalent per m/s^2 of a keypoint's acceleration
    finger_accel: float = 0.02  # per rad/s^2 of a finger angle's acceleration
    huber_px: float = 4.0  # reprojection beyond this costs linearly
    max_gap_s: float = 0.5  # lost stretches up to this long between tracked frames are filled
    iterations: int = 8


@dataclass(frozen=True)
class TemporalFit:
    params: np.ndarray  # (N, P), NaN where the hand stays lost
    filled: np.ndarray  # (N,) bool: no detection, the pose is the motion prior's


def gaps_to_fill(times: np.ndarray, seen: np.ndarray, max_gap_s: float) -> np.ndarray:
    """(N,) bool: the unseen frames lying between two seen frames at most max_gap_s apart."""
    fill = np.zeros(len(seen), dtype=bool)
    idx = np.flatnonzero(seen)
    for a, b in zip(idx, idx[1:]):
        if b - a > 1 and times[b] - times[a] <= max_gap_s:
            fill[a + 1:b] = True
    return fill


def _interpolate(params: np.ndarray, times: np.ndarray, seen: np.ndarray, fill: np.ndarray) -> np.ndarray:
    """params with the frames to fill set between their seen neighbours (a slerp of the root,
    linear otherwise): where the solve starts."""
    out = params.copy()
    idx = np.flatnonzero(seen)
    for i in np.flatnonzero(fill):
        b = idx[np.searchsorted(idx, i)]
        a = idx[np.searchsorted(idx, i) - 1]
        u = (times[i] - times[a]) / (times[b] - times[a]) if times[b] > times[a] else (i - a) / (b - a)
        out[i] = params[a] + u * (params[b] - params[a])
        out[i, :3] = Slerp([0, 1], Rotation.from_rotvec(params[[a, b], :3]))(u).as_rotvec()
    return out


def _accel_coefficients(times: np.ndarray) -> np.ndarray:
    """(N, 3): the second derivative at frame i as c0 x[i-1] + c1 x[i] + c2 x[i+1] (irregular
    steps allowed); rows 0 and N-1 unused."""
    h = np.diff(times)
    h = np.where(h > 0, h, DEFAULT_DT)
    c = np.zeros((len(times), 3))
    h0, h1 = h[:-1], h[1:]
    c[1:-1] = np.stack([2 / (h0 * (h0 + h1)), -2 / (h0 * h1), 2 / (h1 * (h0 + h1))], axis=1)
    return c


class _Problem:
    """The joint least squares over the active frames (seen or to fill), in their order."""

    def __init__(self, fitter: PoseFitter, times, kp2d, world, seen, active, w: TemporalWeights):
        self.fitter, self.w = fitter, w
        self.kp2d = kp2d[active]
        self.seen = seen[active]
        self.world = [fitter.world_target(w) if s and np.isfinite(w).all() else None
                      for w, s in zip(world[active], self.seen)]
        idx = np.flatnonzero(active)
        # A triple (j-1, j, j+1) of active frames that are neighbours in the recording too.
        centre = (np.diff(idx[:-1]) == 1) & (np.diff(idx[1:]) == 1)
        self.centres = np.flatnonzero(centre) + 1
        self.coef = _accel_coefficients(times)[idx[self.centres]]

    def evaluate(self, params: np.ndarray) -> dict:
        m, P = params.shape
        kp = np.zeros((m, 63))
        jac = np.zeros((m, P, 63))
        data: list[tuple[np.ndarray, np.ndarray] | None] = []
        for j in range(m):
            if self.seen[j]:
                r, jr, x, jx = self.fitter.frame_terms(params[j], self.kp2d[j], self.world[j])
                data.append((r, jr))
            else:
                x, jx = self.fitter.keypoints_jacobian(params[j])
                data.append(None)
            kp[j], jac[j] = x.ravel(), jx.reshape(P, 63)
        return {"params": params, "kp": kp, "jac": jac, "data": data}

    def huber_scale(self, state: dict) -> list[np.ndarray | None]:
        """Per data frame, the row scale making its squared reprojection Huber's loss (IRLS)."""
        out: list[np.ndarray | None] = []
        for d in state["data"]:
            if d is None:
                out.append(None)
                continue
            s = np.ones(len(d[0]))
            e = np.linalg.norm(d[0][:42].reshape(21, 2), axis=1)
            s[:42] = np.repeat(np.sqrt(np.minimum(1.0, self.w.huber_px / np.maximum(e, 1e-9))), 2)
            out.append(s)
        return out

    def _accel(self, state: dict) -> tuple[np.ndarray, np.ndarray]:
        c, k = self.coef, self.centres
        kp, fingers = state["kp"], state["params"][:, 6:]
        ra = self.w.accel * sum(c[:, q, None] * kp[k - 1 + q] for q in range(3))
        rf = self.w.finger_accel * sum(c[:, q, None] * fingers[k - 1 + q] for q in range(3))
        return ra, rf

    def cost(self, state: dict, scale: list) -> float:
        total = sum(float(np.sum((d[0] * s) ** 2)) for d, s in zip(state["data"], scale) if d is not None)
        if len(self.centres):
            ra, rf = self._accel(state)
            total += float(np.sum(ra ** 2) + np.sum(rf ** 2))
        return total

    def normal_equations(self, state: dict, scale: list) -> tuple[np.ndarray, np.ndarray]:
        """Blocks (M, 3, P, P) of J^T J ([j, d]: frame j with frame j + d) and J^T r (M, P)."""
        m, P = state["params"].shape
        blocks = np.zeros((m, 3, P, P))
        grad = np.zeros((m, P))
        for j, (d, s) in enumerate(zip(state["data"], scale)):
            if d is not None:
                r, jr = d[0] * s, d[1] * s
                blocks[j, 0] += jr @ jr.T
                grad[j] += jr @ r
        if not len(self.centres):
            return blocks, grad
        ra, rf = self._accel(state)
        c, k, wa, wf = self.coef, self.centres, self.w.accel, self.w.finger_accel
        jac = state["jac"]
        for a in range(3):
            ja = wa * c[:, a, None, None] * jac[k - 1 + a]
            grad[k - 1 + a] += (ja @ ra[:, :, None])[:, :, 0]
            grad[k - 1 + a, 6:] += wf * c[:, a, None] * rf
            for b in range(a, 3):
                jb = wa * c[:, b, None, None] * jac[k - 1 + b]
                blocks[k - 1 + a, b - a] += ja @ jb.transpose(0, 2, 1)
                diag = (wf ** 2 * c[:, a] * c[:, b])[:, None]
                f = 6 + np.arange(P - 6)
                blocks[(k - 1 + a)[:, None], b - a, f, f] += diag
        return blocks, grad


def _banded(blocks: np.ndarray) -> np.ndarray:
    """Block rows (M, 3, P, P) of a symmetric matrix -> its lower band (n, 3P): [i, d] holds
    the entry (i, i - d)."""
    m, _, P, _ = blocks.shape
    band = np.zeros((m * P, 3 * P))
    r, c = np.meshgrid(np.arange(P), np.arange(P), indexing="ij")
    for d in range(3):
        keep = (c >= r) if d == 0 else np.ones((P, P), dtype=bool)
        rows, cols = r[keep], c[keep]  # block (j, j + d): entry (P j + r, P (j + d) + c)
        j = np.arange(m - d)[:, None]
        band[P * (j + d) + cols, P * d + cols - rows] = blocks[:m - d, d][:, rows, cols]
    return band


@njit(cache=True)
def _band_solve(band, b):
    """Solve A x = b for a symmetric positive definite A given as its lower band (n, w):
    banded Cholesky, O(n w^2) (LAPACK's pbsv is 30x slower here). -> x, or None when A is
    not positive definite."""
    n, w = band.shape
    low = np.zeros((n, w))  # low[i, d] = L[i, i - d]
    for i in range(n):
        for d in range(min(i, w - 1), -1, -1):
            k = i - d
            s = band[i, d]
            for m in range(max(i - w + 1, k - w + 1), k):
                s -= low[i, i - m] * low[k, k - m]
            if d == 0:
                if s <= 0:
                    return None
                low[i, 0] = np.sqrt(s)
            else:
                low[i, d] = s / low[k, 0]
    y = b.copy()
    for i in range(n):
        for d in range(1, min(i, w - 1) + 1):
            y[i] -= low[i, d] * y[i - d]
        y[i] /= low[i, 0]
    for i in range(n - 1, -1, -1):
        for d in range(1, min(n - 1 - i, w - 1) + 1):
            y[i] -= low[i + d, d] * y[i + d]
        y[i] /= low[i, 0]
    return y


def _solve(problem: _Problem, start: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Projected Levenberg-Marquardt over all active frames at once."""
    x = np.minimum(np.maximum(start, lower), upper)
    state = problem.evaluate(x)
    scale = problem.huber_scale(state)
    cost = problem.cost(state, scale)
    lam = 1e-3
    for _ in range(problem.w.iterations):
        blocks, grad = problem.normal_equations(state, scale)
        band = _banded(blocks)
        band[:, 0] += lam * band[:, 0] + 1e-9
        solved = _band_solve(band, grad.ravel())
        if solved is None:
            lam *= 8
            continue
        step = solved.reshape(x.shape)
        cand = problem.evaluate(np.minimum(np.maximum(x - step, lower), upper))
        c_new = problem.cost(cand, scale)
        if c_new < cost:
            gain = cost - c_new
            x, state = cand["params"], cand
            scale = problem.huber_scale(state)
            cost = problem.cost(state, scale)
            lam = max(lam / 3, 1e-7)
            if gain < 1e-4 * cost:
                break
        else:
            lam *= 8
    return x


def fit_sequence(fitter: PoseFitter, times: np.ndarray, kp2d: np.ndarray, world: np.ndarray,
                 params: np.ndarray, weights: TemporalWeights = TemporalWeights()) -> TemporalFit:
    """All frames of a recording jointly: times (N,) s, kp2d (N, 21, 2) px and world (N, 21, 3) m
    as detected (NaN where no hand was found), params (N, P) the per-frame fits (their start;
    NaN where lost) -> the poses and which frames the motion prior filled."""
    seen = np.isfinite(params).all(axis=1) & np.isfinite(kp2d).all(axis=(1, 2))
    fill = gaps_to_fill(times, seen, weights.max_gap_s)
    active = seen | fill
    out = np.full_like(params, np.nan)
    if not seen.any():
        return TemporalFit(out, fill)
    start = _interpolate(params, times, seen, fill)[active]
    problem = _Problem(fitter, times, kp2d, world, seen, active, weights)
    out[active] = _solve(problem, start, fitter.art.lower, fitter.art.upper)
    return TemporalFit(out, fill)
