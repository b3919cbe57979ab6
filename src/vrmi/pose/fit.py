"""Model fitting to detected keypoints: per-frame pose and per-recording shape.

Each frame solves, within anatomical limits (articulation.py),

    min_p  sum w_k^2 |project(kp_k(p)) - kp2d_k|^2 / 1 px^2  (reprojection)
         + w_world^2 sum |rel(kp(p)) - s * rel(world)|^2     (depth cue)
         + w_prior^2 |angles(p)|^2                           (rest-pose prior)

where rel() is relative to the wrist and world are MediaPipe's metric
landmarks: a monocular 2D fit alone cannot tell a finger bending towards the
camera from one bending away. w_k (root mean square 1) is the inverse of how far
MediaPipe's landmark k errs (FitWeights.keypoint_sigma; None: all 1).
Per frame, the solver (pose/solver.py) is a compiled projected
Levenberg-Marquardt with the exact Jacobian: about a millisecond a frame. The
shape, once per recording, is fitted here in numpy with finite differences over
the batched skeleton.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from vrmi.hand import HandModel, HandShape, RestHand, lbs
from vrmi.hand.articulation import NUM_PARAMS, Articulation, build_articulation
from vrmi.pose import solver

PALM = [0, 5, 9, 13, 17]  # wrist and the four finger MCPs: a rigid-ish base
# MediaPipe's median 2D error per keypoint (a fraction of the hand's box) against the model's
# keypoints, on renders of other hands than the samples' and never the real photos
# (bench/calibrate_keypoints.py --sigma 202 303 404 505 606, with the offsets in use): its
# wrist errs over twice as far as its finger joints, its knuckles half as far again, where the
# rigid palm knows better.
KEYPOINT_SIGMA_2D = (
    0.043, 0.039, 0.035, 0.025, 0.029, 0.031, 0.020, 0.018, 0.016, 0.028, 0.020, 0.019,
    0.022, 0.025, 0.019, 0.017, 0.019, 0.025, 0.017, 0.018, 0.023,
)


@dataclass(frozen=True)
class FitWeights:
    world: float = 100.0  # per metre: 1 cm of 3D disagreement costs as much as 1 px
    prior: float = 0.5  # per radian of joint angle
    shape_prior: float = 5.0  # per unit shape coefficient, against ~500 residuals
    # Each keypoint's 2D error sigma (real photos 0.0804 of the box, not 0.0827, for ±0.1 px
    # of refined mesh error on the renders, docs/pose_accuracy.md); None: all alike.
    keypoint_sigma: tuple[float, ...] | None = KEYPOINT_SIGMA_2D


class PoseFitter:
    """Fits one shaped hand to per-frame detections through one camera."""

    def __init__(self, model: HandModel, articulation: Articulation, shape: HandShape,
                 K: np.ndarray, weights: FitWeights = FitWeights()):
        self.model, self.art, self.K, self.w = model, articulation, K, weights
        self.w2d = keypoint_weights(weights.keypoint_sigma)
        self.set_shape(shape)

    def set_shape(self, shape: HandShape) -> None:
        self.shape = shape
        self.rest: RestHand = self.model.rest(shape)
        self._palm_size = _palm_size(self.rest.keypoints)
        m, art = self.model, self.art
        attach = m.keypoint_joints
        below = np.eye(m.num_joints, dtype=bool)  # below[a, j]: a is j or above it
        for j, p in enumerate(m.parents):
            if p >= 0:
                below[:, j] |= below[:, p]
        self._kernel = (
            np.asarray(m.parents, np.int64), self.rest.joints,
            self.rest.keypoints - self.rest.joints[attach], np.asarray(attach, np.int64),
            np.asarray(art.dof_joint, np.int64), art.dof_axis,
            below[art.dof_joint][:, attach], int(art.root_joint),
        )

    def keypoints_camera(self, params: np.ndarray) -> np.ndarray:
        """(..., P) -> (..., 21, 3) keypoints in camera space."""
        kp = self.model.keypoints(self.rest, self.art.local_rotmats(params))
        return kp + params[..., None, 3:6]

    def _residuals(self, params: np.ndarray, kp2d: np.ndarray, world_rel: np.ndarray | None):
        cam = self.keypoints_camera(params)
        res = [((lbs.project(cam, self.K) - kp2d) * self.w2d[:, None]).reshape(len(params), -1)]
        if world_rel is not None:
            rel = cam - cam[:, :1]
            res.append(self.w.world * (rel - world_rel).reshape(len(params), -1))
        res.append(self.w.prior * params[:, 6:])
        return np.concatenate(res, axis=1)

    def world_target(self, world: np.ndarray) -> np.ndarray:
        """(21, 3) world landmarks -> relative to the wrist, at the model's palm size: what the
        fitted keypoints relative to the wrist are drawn to."""
        rel = world - world[0]
        return rel * (self._palm_size / _palm_size(world))

    def initial_params(self, kp2d: np.ndarray, world: np.ndarray | None) -> np.ndarray:
        """A starting pose from one detection: rigid palm alignment (none without world
        landmarks: the palm faces the camera), open fingers."""
        p = np.zeros(NUM_PARAMS)
        src = self.rest.keypoints[PALM] - self.rest.keypoints[0]
        if world is not None:
            rot, _ = Rotation.align_vectors(self.world_target(world)[PALM], src)
            p[:3] = rot.as_rotvec()
        # Depth from the palm's metric size against its size in pixels.
        palm3d = np.linalg.norm(src[1:], axis=1).mean()
        palm2d = np.linalg.norm(kp2d[PALM[1:]] - kp2d[0], axis=1).mean()
        z = self.K[0, 0] * palm3d / max(palm2d, 1e-6)
        p[3:6] = np.linalg.solve(self.K, np.array([kp2d[0, 0], kp2d[0, 1], 1.0])) * z
        return p

    def fit(self, kp2d: np.ndarray, world: np.ndarray | None = None,
            init: np.ndarray | None = None, iterations: int = 10,
            restart_px: float = 3.0) -> np.ndarray:
        """One frame: kp2d (21, 2) pixels, world (21, 3) metres -> params (P,).

        init: the previous frame's parameters when tracking; otherwise a fresh
        start from the palm alignment with more iterations. A tracked fit that
        ends more than restart_px off the detections may sit in a wrong basin
        (a thumb folded the other way): it is also solved fresh, and the lower
        cost wins, so tracking cannot drift away for good.
        """
        use_world = world is not None
        world_rel = self.world_target(world) if world is not None else np.zeros((21, 3))

        def solve(start: np.ndarray, n: int, tol: float) -> tuple[np.ndarray, float]:
            return solver.levenberg_marquardt(
                np.asarray(start, dtype=float), self.art.lower, self.art.upper, n, tol,
                np.asarray(kp2d, dtype=float), self.w2d, world_rel, use_world, self.K, self.w.world,
                self.w.prior, *self._kernel)

        # A cold start has far to go and must not stop on a slow stretch. Fingers
        # start a third flexed (fewer joints fold the wrong way than from straight);
        # if that ends off the detections, straight fingers get a try as well.
        def cold() -> tuple[np.ndarray, float]:
            start = self.initial_params(kp2d, world)
            bent = start.copy()
            bent[6:] = self.art.clip(0.3 * np.nan_to_num(self.art.upper))[6:]
            best = solve(bent, max(iterations, 40), 1e-4)
            if self.reprojection_px(best[0], kp2d).mean() > 1.0:
                straight = solve(start, max(iterations, 40), 1e-4)
                best = min(best, straight, key=lambda r: r[1])
            return best

        if init is None:
            return cold()[0]
        p, cost = solve(init, iterations, 1e-2)
        if self.reprojection_px(p, kp2d).mean() > restart_px:
            fresh, fresh_cost = cold()
            if fresh_cost < cost:
                return fresh
        return p

    def frame_terms(self, params: np.ndarray, kp2d: np.ndarray, world_rel: np.ndarray | None,
                    align_palm: bool = False
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """fit()'s residuals for one frame (reprojection px, world agreement, rest prior), their
        exact Jacobian, and the posed keypoints with theirs: (P,), (21, 2), world_target(world)
        or None -> r (R,), jacobian (P, R), keypoints (21, 3), keypoint jacobian (P, 21, 3).
        align_palm: world_rel is first turned onto the posed palm (palm_aligned), so that it
        pulls on the fingers relative to the palm and not on the hand's orientation."""
        p = np.asarray(params, dtype=float)
        x, jx = solver.keypoints_jacobian(p, *self._kernel)
        if align_palm and world_rel is not None:
            world_rel = palm_aligned(world_rel, x - x[0])
        return (*self.posed_terms(p, x, jx, kp2d, world_rel), x, jx)

    def posed_terms(self, params: np.ndarray, x: np.ndarray, jx: np.ndarray, kp2d: np.ndarray,
                    world_rel: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """frame_terms' r and jacobian at keypoints already posed (x, jx of keypoints_jacobian,
        world_rel already aligned): the joint fit over time poses and aligns all frames at once."""
        return solver.terms(x, jx, params, np.asarray(kp2d, dtype=float), self.w2d,
                            world_rel if world_rel is not None else np.zeros((21, 3)),
                            world_rel is not None, self.K, self.w.world, self.w.prior)

    def keypoints_jacobian(self, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P,) -> keypoints (21, 3) camera space and their Jacobian (P, 21, 3)."""
        return solver.keypoints_jacobian(np.asarray(params, dtype=float), *self._kernel)

    def reprojection_px(self, params: np.ndarray, kp2d: np.ndarray) -> np.ndarray:
        """(P,), (21, 2) -> (21,) pixel distance of each fitted keypoint to the detection."""
        kp, _ = solver.keypoints_jacobian(np.asarray(params, dtype=float), *self._kernel)
        return np.linalg.norm(lbs.project(kp, self.K) - kp2d, axis=-1)


def make_fitter(model: HandModel, K: np.ndarray, length_m: float | None = None,
                articulation: Articulation | None = None,
                weights: FitWeights = FitWeights()) -> PoseFitter:
    """A fitter of the model's mean shape through camera K (3, 3), scaled to a wrist-to-
    middle-tip length_m (None: the model's own scale). Pass articulation to share one
    that is already built for this model."""
    shape = model.mean_shape() if length_m is None else model.with_length(model.mean_shape(), length_m)
    return PoseFitter(model, articulation or build_articulation(model), shape, K, weights)


def palm_aligned(world_rel: np.ndarray, keypoints_rel: np.ndarray) -> np.ndarray:
    """world_rel (..., 21, 3) turned about the wrist so that its palm (PALM) lies best on that
    of keypoints_rel (..., 21, 3), both relative to the wrist (a batch of frames at once).
    MediaPipe's world landmarks get the hand's orientation wrong by 14 and 32 degrees (median,
    bench/pose.py's two samples) while their fingers relative to the palm are the depth cue
    the fit needs."""
    h = np.swapaxes(world_rel[..., PALM, :], -1, -2) @ keypoints_rel[..., PALM, :]
    u, _, vt = np.linalg.svd(h)
    v, ut = np.swapaxes(vt, -1, -2), np.swapaxes(u, -1, -2)
    flip = np.zeros(h.shape)  # diag(1, 1, d): a reflection undone
    flip[..., 0, 0] = flip[..., 1, 1] = 1.0
    flip[..., 2, 2] = np.sign(np.linalg.det(v @ ut))
    return world_rel @ np.swapaxes(v @ flip @ ut, -1, -2)


def keypoint_weights(sigma: tuple[float, ...] | None) -> np.ndarray:
    """(21,) reprojection weights: inverse to each keypoint's error sigma, root mean square 1
    so that the 2D term keeps its weight against the others; None: all 1."""
    if sigma is None:
        return np.ones(21)
    w = 1 / np.asarray(sigma, dtype=float)
    return w / np.sqrt(np.mean(w**2))


def _palm_size(kp: np.ndarray) -> float:
    """Wrist-to-knuckle distances: rigid in every pose, so they fix the scale of
    MediaPipe's world landmarks against the model's."""
    return float(np.linalg.norm(kp[PALM[1:]] - kp[0], axis=-1).sum())


def fit_shape(fitter: PoseFitter, detections: list[tuple[np.ndarray, np.ndarray]],
              hand_length_m: float, rounds: int = 2) -> tuple[HandShape, list[np.ndarray]]:
    """One shape for a recording, fitted over key frames.

    detections: [(kp2d (21, 2), world (21, 3))] of well-detected frames.
    Alternates per-frame poses with the shared shape coefficients; the metric
    scale is pinned to hand_length_m, which monocular images cannot observe.
    Returns (shape, per-key-frame params).
    """
    model = fitter.model
    betas = np.zeros(model.num_betas)
    poses = [fitter.fit(kp, w) for kp, w in detections]
    kp2d = np.stack([kp for kp, _ in detections])

    def residual(b: np.ndarray, frames: np.ndarray) -> np.ndarray:
        fitter.set_shape(model.with_length(HandShape(b), hand_length_m))
        world_rel = np.stack([fitter.world_target(w) for _, w in detections])
        r = fitter._residuals(frames, kp2d, world_rel)[:, :-(NUM_PARAMS - 6)]
        return np.concatenate([r.ravel(), fitter.w.shape_prior * b])

    for _ in range(rounds):
        # Ten coefficients once per recording: scipy's trust-region solver, within
        # +-3 standard deviations of the population the shape space was built from.
        betas = least_squares(residual, betas, bounds=(-3.0, 3.0), diff_step=1e-3, max_nfev=20,
                              args=(np.stack(poses),)).x
        fitter.set_shape(model.with_length(HandShape(betas), hand_length_m))
        poses = [fitter.fit(kp, w, init=p) for p, (kp, w) in zip(poses, detections)]
    return fitter.shape, poses
