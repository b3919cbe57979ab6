"""Offline: the poses of a whole recording fitted jointly over time.

The per-frame fit (fit.py) sees one frame's detections, and MediaPipe's keypoints shake by
a pixel or so from frame to frame: the fit passed that on, and the causal One Euro filter
that calms it lags behind the hand. Once a recording is complete, every frame is solved at
once, with the recording's one shape:

    min  sum_i |fit.py's terms at frame i|^2                      (frames with a detection)
       + w_acc^2 sum_i,k rho(|acceleration of keypoint k at i|)   (m/s^2: the motion prior)
       + w_dof^2 sum_i,d rho(|acceleration of finger angle d|)    (rad/s^2: what no keypoint shows)

within the joint limits, the world landmarks turned onto each frame's fitted palm
(fit.palm_aligned: MediaPipe's orientation of the hand is its weakest part), the reprojection
under a Huber loss (a swapped fingertip in one
frame is outvoted by its neighbours instead of bending the pose). rho is Cauchy's loss
(a0^2 log(1 + (a / a0)^2), by reweighted least squares): jitter is small and everywhere and
costs as under a Gaussian, a real reversal (a tap, the turn at a fist's extreme) is large and
rare and costs little more, so it is not flattened. Cauchy's loss has local minima: it
starts from the Gaussian prior's solution, where a one-frame spike of the per-frame fit is
already smoothed away (from the per-frame fit it would keep every spike as a "fast motion").
The motion prior ties a frame to two neighbours on each side, so the normal equations are
banded (3 x 28 wide) and a projected Levenberg-Marquardt step is one banded Cholesky solve
(compiled): linear in the recording's length. A frame borrows evidence from the frames
after it as much as from those before, so there is no lag. Lost frames between two tracked
ones at most max_gap_s apart have no data term: the motion prior fills them, and they are
marked as filled; longer gaps and the recording's ends stay lost.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import numpy as np
from numba import njit
from scipy.spatial.transform import Rotation, Slerp

from vrmi.pose.fit import PoseFitter, palm_aligned

DEFAULT_DT = 1 / 30  # seconds between frames whose times do not increase (an image folder)
ANGLE_PER_ACCEL = 50.0  # rad/s^2 of a finger angle counted as 1 m/s^2 by the robust loss's scale


@dataclass(frozen=True)
class TemporalWeights:
    # bench/pose.py's two samples and bench/clinical.py's 4 s clips, in one run (per frame;
    # Gaussian prior at 1, the previous default; this one): jitter 12x / 38x, 2.8x / 5.0x,
    # 1.3x / 2.0x the truth's (95th percentile 10x / 50x, 1.3x / 1.6x, 0.8x / 0.7x); PA-MPJPE
    # 7.6, 6.5, 5.9 mm; tapping amplitude 33, 44, 30 % short; TAM error 22, 37, 15 degrees; ROM
    # extreme error at most 42, 46, 42; angle error 7.9, 7.7, 8.0. A Gaussian prior flattens
    # the 2.5 Hz taps (at weight 3: 64 % short); Cauchy from the per-frame start matched per
    # frame's ROM and TAM only by keeping its one-frame spikes (95th percentile 4x / 16x). The
    # clinical figures rest on a few extremes of one clip each and move by +-10 degrees between
    # neighbouring weights (accel 4 or 7, scale 0.7 or 1.5): 5 and 1 sit mid-way.
    accel: float = 5.0  # px-equivalent per m/s^2 of a keypoint's acceleration
    finger_accel: float = 0.02  # per rad/s^2 of a finger angle's acceleration
    huber_px: float = 4.0  # reprojection beyond this costs linearly
    # Cauchy scale of the motion prior, m/s^2 (ANGLE_PER_ACCEL times it in rad/s^2 for the
    # angles): a tap's reversal (~10 m/s^2 at a fingertip) costs little more than jitter; 0: Gaussian
    accel_robust: float = 1.0
    max_gap_s: float = 0.5  # lost stretches up to this long between tracked frames are filled
    # MediaPipe's world landmarks turned onto each frame's fitted palm before they are compared
    # (fit.palm_aligned): they shape the fingers, the 2D keypoints and the motion prior orient
    # the hand. bench/pose.py --quick, mesh error / PA-MPJPE, demo and second sample: without
    # 4.63 px / 5.90 mm and 4.67 px / 10.53 mm, with 4.41 / 5.03 and 4.10 / 10.56.
    world_palm_aligned: bool = True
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
        self.world: list[np.ndarray | None] = [
            fitter.world_target(w) if s and np.isfinite(w).all() else None
            for w, s in zip(world[active], self.seen)]
        targets = [(j, w) for j, w in enumerate(self.world) if w is not None]
        self._has_world = [j for j, _ in targets]
        self._world_stack = np.stack([w for _, w in targets]) if targets else None
        idx = np.flatnonzero(active)
        # A triple (j-1, j, j+1) of active frames that are neighbours in the recording too.
        centre = (np.diff(idx[:-1]) == 1) & (np.diff(idx[1:]) == 1)
        self.centres = np.flatnonzero(centre) + 1
        self.coef = _accel_coefficients(times)[idx[self.centres]]

    def _aligned_world(self, x: np.ndarray) -> list[np.ndarray | None]:
        """The world targets, each turned onto its frame's posed palm (x (M, 21, 3)) when the
        weights ask for it: all frames in one batch (fit.palm_aligned)."""
        if not self.w.world_palm_aligned or self._world_stack is None:
            return self.world
        has = self._has_world
        aligned = palm_aligned(self._world_stack, x[has] - x[has, :1])
        world = list(self.world)
        for i, j in enumerate(has):
            world[j] = aligned[i]
        return world

    def evaluate(self, params: np.ndarray) -> dict:
        m, P = params.shape
        posed = [self.fitter.keypoints_jacobian(p) for p in params]
        x, jx = np.stack([x for x, _ in posed]), np.stack([jx for _, jx in posed])
        world = self._aligned_world(x)
        data = [self.fitter.posed_terms(params[j], x[j], jx[j], self.kp2d[j], world[j])
                if self.seen[j] else None for j in range(m)]
        return {"params": params, "kp": x.reshape(m, 63), "jac": jx.reshape(m, P, 63), "data": data}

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

    def _raw_accel(self, state: dict) -> tuple[np.ndarray, np.ndarray]:
        """Per triple of neighbours, the keypoints' (M', 63) m/s^2 and finger angles' (M', 22)
        rad/s^2 accelerations."""
        c, k = self.coef, self.centres
        kp, fingers = state["kp"], state["params"][:, 6:]
        return (sum(c[:, q, None] * kp[k - 1 + q] for q in range(3)),
                sum(c[:, q, None] * fingers[k - 1 + q] for q in range(3)))

    def accel_scale(self, state: dict) -> tuple[np.ndarray, np.ndarray] | None:
        """Per keypoint (its 3 rows) and finger angle of each acceleration term, the row scale
        making its square Cauchy's loss (IRLS); None: Gaussian."""
        a0 = self.w.accel_robust
        if not a0 or not len(self.centres):
            return None
        kp, fingers = self._raw_accel(state)
        size = np.linalg.norm(kp.reshape(-1, 21, 3), axis=2) / a0
        turn = np.abs(fingers) / (ANGLE_PER_ACCEL * a0)
        return np.repeat(1 / np.sqrt(1 + size ** 2), 3, axis=1), 1 / np.sqrt(1 + turn ** 2)

    def _accel(self, state: dict, robust: tuple | None) -> tuple[np.ndarray, np.ndarray]:
        kp, fingers = self._raw_accel(state)
        ra, rf = self.w.accel * kp, self.w.finger_accel * fingers
        if robust is not None:
            ra, rf = ra * robust[0], rf * robust[1]
        return ra, rf

    def scales(self, state: dict) -> tuple[list, tuple | None]:
        """The IRLS row scales at state: the reprojection's (Huber) and the motion prior's."""
        return self.huber_scale(state), self.accel_scale(state)

    def cost(self, state: dict, scales: tuple) -> float:
        scale, robust = scales
        total = sum(float(np.sum((d[0] * s) ** 2)) for d, s in zip(state["data"], scale) if d is not None)
        if len(self.centres):
            ra, rf = self._accel(state, robust)
            total += float(np.sum(ra ** 2) + np.sum(rf ** 2))
        return total

    @staticmethod
    def _data_equations(data: list, scale: list, blocks: np.ndarray, grad: np.ndarray) -> None:
        """The data terms' J^T J and J^T r added into blocks and grad, the frames with as
        many rows (with world landmarks or without) in one batched product."""
        frames: dict[int, list[int]] = {}
        for j, d in enumerate(data):
            if d is not None:
                frames.setdefault(len(d[0]), []).append(j)
        for idx in frames.values():
            r = np.stack([data[j][0] * scale[j] for j in idx])
            jr = np.stack([data[j][1] * scale[j] for j in idx])
            blocks[idx, 0] += jr @ jr.transpose(0, 2, 1)
            grad[idx] += (jr @ r[:, :, None])[:, :, 0]

    def normal_equations(self, state: dict, scales: tuple) -> tuple[np.ndarray, np.ndarray]:
        """Blocks (M, 3, P, P) of J^T J ([j, d]: frame j with frame j + d) and J^T r (M, P)."""
        scale, robust = scales
        m, P = state["params"].shape
        blocks = np.zeros((m, 3, P, P))
        grad = np.zeros((m, P))
        self._data_equations(state["data"], scale, blocks, grad)
        if not len(self.centres):
            return blocks, grad
        ra, rf = self._accel(state, robust)
        c, k, wa, wf = self.coef, self.centres, self.w.accel, self.w.finger_accel
        sa, sf = robust if robust is not None else (np.ones_like(ra), np.ones_like(rf))
        # Each neighbour's rows of the keypoints' acceleration, (M', P, 63), built once.
        ja = [wa * c[:, a, None, None] * state["jac"][k - 1 + a] * sa[:, None, :] for a in range(3)]
        f = 6 + np.arange(P - 6)
        for a in range(3):
            grad[k - 1 + a] += (ja[a] @ ra[:, :, None])[:, :, 0]
            grad[k - 1 + a, 6:] += wf * c[:, a, None] * sf * rf
            for b in range(a, 3):
                blocks[k - 1 + a, b - a] += ja[a] @ ja[b].transpose(0, 2, 1)
                diag = wf ** 2 * c[:, a, None] * c[:, b, None] * sf ** 2
                blocks[(k - 1 + a)[:, None], b - a, f, f] += diag
        return blocks, grad


@functools.lru_cache(maxsize=4)
def _band_places(m: int, P: int) -> tuple[tuple[np.ndarray, ...], ...]:
    """Per block diagonal d (0..2), where _banded puts its entries: (band rows, band columns,
    block rows, block columns). The same for every iteration of a solve: built once."""
    r, c = np.meshgrid(np.arange(P), np.arange(P), indexing="ij")
    places = []
    for d in range(3):
        keep = (c >= r) if d == 0 else np.ones((P, P), dtype=bool)
        rows, cols = r[keep], c[keep]  # block (j, j + d): entry (P j + r, P (j + d) + c)
        j = np.arange(m - d)[:, None]
        places.append((P * (j + d) + cols, P * d + cols - rows, rows, cols))
    return tuple(places)


def _banded(blocks: np.ndarray) -> np.ndarray:
    """Block rows (M, 3, P, P) of a symmetric matrix -> its lower band (n, 3P): [i, d] holds
    the entry (i, i - d)."""
    m, _, P, _ = blocks.shape
    band = np.zeros((m * P, 3 * P))
    for d, (band_rows, band_cols, rows, cols) in enumerate(_band_places(m, P)):
        band[band_rows, band_cols] = blocks[:m - d, d][:, rows, cols]
    return band


@njit(cache=True)
def _band_factor(band):
    """The Cholesky factor L of a symmetric positive definite A given as its lower band (n, w),
    row by row: low[i, m + w - 1 - i] = L[i, m] (a row's entries side by side, for the inner
    products). Four columns of a row are summed side by side (independent chains, each in
    the order of the one-column form, so the factor is the same to the bit) and then finished
    in turn: the sum alone waits on each add. -> low, or None when A is not positive definite."""
    n, w = band.shape
    low = np.zeros((n, w))
    for i in range(n):
        start, o = max(0, i - w + 1), w - 1 - i
        row = low[i, start + o:]
        k = start
        while k <= i:
            c0 = low[k, start + w - 1 - k:]
            if k + 3 < i:
                c1, c2, c3 = (low[k + 1, start + w - 2 - k:], low[k + 2, start + w - 3 - k:],
                              low[k + 3, start + w - 4 - k:])
                s0, s1, s2, s3 = band[i, i - k], band[i, i - k - 1], band[i, i - k - 2], band[i, i - k - 3]
                for m in range(k - start):
                    a = row[m]
                    s0 -= a * c0[m]
                    s1 -= a * c1[m]
                    s2 -= a * c2[m]
                    s3 -= a * c3[m]
                d = k - start  # the four new entries' places in row
                row[d] = s0 / c0[d]
                s1 -= row[d] * c1[d]
                row[d + 1] = s1 / c1[d + 1]
                s2 -= row[d] * c2[d]
                s2 -= row[d + 1] * c2[d + 1]
                row[d + 2] = s2 / c2[d + 2]
                s3 -= row[d] * c3[d]
                s3 -= row[d + 1] * c3[d + 1]
                s3 -= row[d + 2] * c3[d + 2]
                row[d + 3] = s3 / c3[d + 3]
                k += 4
                continue
            s = band[i, i - k]
            for m in range(k - start):
                s -= row[m] * c0[m]
            if k == i:
                if s <= 0:
                    return None
                low[i, w - 1] = np.sqrt(s)
            else:
                row[k - start] = s / c0[k - start]
            k += 1
    return low


@njit(cache=True)
def _band_solve(band, b):
    """Solve A x = b for a symmetric positive definite A given as its lower band (n, w):
    banded Cholesky, O(n w^2) (scipy's solveh_banded, LAPACK pbsv, takes 87 ms to its 9 on
    the demo). -> x, or None when A is not positive definite."""
    n, w = band.shape
    low = _band_factor(band)
    if low is None:
        return None
    y = b.copy()
    for i in range(n):
        for d in range(1, min(i, w - 1) + 1):
            y[i] -= low[i, w - 1 - d] * y[i - d]
        y[i] /= low[i, w - 1]
    for i in range(n - 1, -1, -1):
        for d in range(1, min(n - 1 - i, w - 1) + 1):
            y[i] -= low[i + d, w - 1 - d] * y[i + d]
        y[i] /= low[i, w - 1]
    return y


def _solve(problem: _Problem, start: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Projected Levenberg-Marquardt over all active frames at once."""
    x = np.minimum(np.maximum(start, lower), upper)
    state = problem.evaluate(x)
    scale = problem.scales(state)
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
            scale = problem.scales(state)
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
    x = start
    stages = [weights]
    if weights.accel_robust:  # graduated: from the Gaussian fit, where a lone spike is gone
        stages.insert(0, replace(weights, accel_robust=0.0))
    for w in stages:
        problem = _Problem(fitter, times, kp2d, world, seen, active, w)
        x = _solve(problem, x, fitter.art.lower, fitter.art.upper)
    out[active] = x
    return TemporalFit(out, fill)
