"""Pose refinement on the hand's silhouette: the fit tightened against the image.

The keypoint fit puts the mesh within a few pixels of the hand. The hand's
silhouette in the image is found by GrabCut (colour models of hand and
background, seeded by the fitted mesh's own silhouette), and the pose is
refined so that the mesh's outline lands on the segmentation's: every moving
joint's rotation gets a small correction (3 DoF, in its own frame, held near
zero by a prior) and the hand a translation, solved by Levenberg-Marquardt on
the segmentation's signed distance at the outline vertices (the keypoints
anchored where the fit put them) with the analytic Jacobian of linear blend
skinning. The refinement is kept only when it raises the overlap (IoU) with
the segmentation; otherwise the fit stands as it was.

refine_track refines every few tracked frames of a recording and carries the
corrections (per joint, and the translation) to the frames between, linearly
in time, so the session's poses and a texture fused on them agree
(docs/texture.md, step 7).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable
from concurrent.futures import Executor, Future
from dataclasses import dataclass, replace
from functools import partial

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from vrmi.errors import VrmiError
from vrmi.hand import HandModel, RestHand, lbs
from vrmi.records import PoseFrame
from vrmi.render.depth import silhouette

MAX_CROP_PX = 320  # GrabCut runs on a crop at most this long (longer: sharper, slower)
# GrabCut's colour models are learnt on the crop shrunk to at most LEARN_PX (at 160 one frame in
# three of the demo's sample came out at IoU 0.950 with the truth, where full GrabCut gives 0.972).
LEARN_PX = 200
PRIOR_PX_PER_RAD = 30.0  # a joint correction of 0.1 rad costs as much as 3 px of outline misfit
MAX_RESIDUAL_PX = 15.0  # a wrong patch of segmentation must not pull far
# After the first round, an outline vertex farther than this from the segmentation's outline is
# taken as mis-segmented (it neither pulls nor counts): the samples' mesh error -0.1..0.2 px.
TIGHT_RESIDUAL_PX = 6.0
KEYPOINT_WEIGHT = 2.0  # a keypoint moved 1 px off the fit costs as much as 2 px of outline misfit
MIN_OUTLINE = 20  # fewer outline vertices in the image than this: the refinement stops
MIN_STEP = 1e-5  # 10 micro-rad / micrometres: far below a pixel
IN_FLIGHT = 4  # refinements handed to a pool and not yet back: the frames they hold stay few


def _graph_cut(crop: np.ndarray, seeds: np.ndarray, iterations: int, learn_px: int) -> np.ndarray:
    """GrabCut's labels of crop (h, w, 3) from seeds (h, w) (cv2.GC_* labels).

    Its colour models are learnt over `iterations` rounds on every few pixels of the crop (at
    most learn_px long: colour statistics need no more, and nearest-pixel shrinking mixes no
    colours across the outline), then one graph cut at the crop's own size with them held:
    the rounds at full size cost 3.7 times as much (docs/processing_speed.md)."""
    bgd, fgd = np.zeros((1, 65)), np.zeros((1, 65))
    s = min(1.0, learn_px / max(crop.shape[:2]))
    small, small_seeds = crop, seeds.copy()
    if s < 1:
        small = cv2.resize(crop, None, fx=s, fy=s, interpolation=cv2.INTER_NEAREST)
        small_seeds = cv2.resize(seeds, (small.shape[1], small.shape[0]), interpolation=cv2.INTER_NEAREST)
    # GrabCut's colour models start from OpenCV's random generator: seeded here, a frame's mask
    # is the same whatever ran before it, in this process or a worker's.
    cv2.setRNGSeed(0)
    # No rectangle with GC_INIT_WITH_MASK; the stubs require one.
    cv2.grabCut(small, small_seeds, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)  # type: ignore[call-overload]
    if s == 1:
        return small_seeds
    labels = seeds.copy()
    cv2.grabCut(crop, labels, None, bgd, fgd, 1, cv2.GC_EVAL_FREEZE_MODEL)  # type: ignore[call-overload]
    return labels


def segment(image: np.ndarray, prior: np.ndarray, iterations: int = 3,
            crop_px: int = MAX_CROP_PX, learn_px: int = LEARN_PX) -> np.ndarray | None:
    """The hand's mask (H, W) uint8 by GrabCut, seeded by prior (the fitted mesh's silhouette);
    learn_px: the size its colour models are learnt at (_graph_cut)."""
    ys, xs = np.nonzero(prior)
    if len(xs) < 50:
        return None
    h, w = prior.shape
    pad = int(0.25 * max(np.ptp(xs), np.ptp(ys))) + 8
    x0, y0 = max(xs.min() - pad, 0), max(ys.min() - pad, 0)
    x1, y1 = min(xs.max() + pad + 1, w), min(ys.max() + pad + 1, h)
    crop, pri = image[y0:y1, x0:x1], prior[y0:y1, x0:x1]
    s = min(1.0, crop_px / max(crop.shape[:2]))
    if s < 1:
        crop = cv2.resize(crop, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        pri = cv2.resize(pri, (crop.shape[1], crop.shape[0]), interpolation=cv2.INTER_NEAREST)
    k = max(3, int(round(0.06 * max(pri.shape))) | 1)
    near = cv2.dilate(pri, np.ones((k, k), np.uint8)) > 0
    core = cv2.erode(pri, np.ones((3, 3), np.uint8)) > 0
    gc = np.full(pri.shape, cv2.GC_BGD, np.uint8)
    gc[near] = cv2.GC_PR_BGD
    gc[pri > 0] = cv2.GC_PR_FGD
    try:
        gc = _graph_cut(crop, gc, iterations, learn_px)
    except cv2.error:
        return None
    fg: np.ndarray = np.isin(gc, (cv2.GC_FGD, cv2.GC_PR_FGD)).astype(np.uint8) * 255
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


# _LEVI_CIVITA[c, a, b]: the c-th component of e_a x e_b.
_LEVI_CIVITA = np.zeros((3, 3, 3))
for _c, _a, _b in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _LEVI_CIVITA[_c, _a, _b], _LEVI_CIVITA[_c, _b, _a] = 1.0, -1.0


def _signed_distance(mask: np.ndarray) -> np.ndarray:
    """Pixels from the mask's outline, negative inside, float32."""
    m = (mask > 0).astype(np.uint8)
    return (cv2.distanceTransform(1 - m, cv2.DIST_L2, 3)
            - cv2.distanceTransform(m, cv2.DIST_L2, 3)).astype(np.float32)


def _sample(field: np.ndarray, q: np.ndarray) -> np.ndarray:
    """field (H, W) bilinearly at pixels q (M, 2), edges replicated -> (M,) float32."""
    q = q.astype(np.float32)
    return cv2.remap(field.astype(np.float32), q[:, 0:1], q[:, 1:2], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)[:, 0]


def _subtree(parents: np.ndarray) -> np.ndarray:
    """(J, J) bool: [j, k] when joint k is j or below it (parents[j] < j)."""
    n = len(parents)
    below = np.eye(n, dtype=bool)
    for k in range(n - 1, 0, -1):
        below[parents[k]] |= below[k]
    return below


def skinned_jacobian(local: np.ndarray, translation: np.ndarray, rest_joints: np.ndarray,
                     parents: np.ndarray, points: np.ndarray, weights: np.ndarray,
                     subtree: np.ndarray, joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rest points posed by blend weights, and their derivatives w.r.t. (translation,
    corrections of the given joints).

    local: (J, 3, 3) local rotations; translation: (3,); rest_joints: (J, 3); parents: (J,);
    points: (M, 3) rest positions; weights: (M, J); subtree: (J, J) as _subtree gives;
    joints: (K,) the corrected joints. Returns (v (M, 3) camera space, dv (M, 3, 3 + 3K),
    column 3 + 3k + i for axis i of joints[k]). A correction d at joint j (local frame,
    R_j <- R_j exp([d]x)) turns everything that joint j's subtree carries about joint j's
    position, about the axis G_j d (G_j: j's world rotation).
    """
    # 1. Each point as each joint alone would carry it, R_j p + (pos_j - R_j r_j): (M, J, 3) by
    #    one product with the rotations stacked (not M x J small ones), and its blend.
    rots, pos = lbs.forward_kinematics(local, rest_joints, parents)
    m, n = len(points), len(rots)
    offset = pos - (rots @ rest_joints[..., None])[..., 0]
    per_joint = (points @ rots.reshape(3 * n, 3).T).reshape(m, n, 3) + offset
    weighted = weights[:, :, None] * per_joint  # (M, J, 3)
    v = weighted.sum(1)
    # 2. The moment of each corrected subtree's weighted points about its joint: (M, K, 3), one
    #    product over the joints for every point and component.
    sub = subtree[joints].T.astype(weights.dtype)  # (J, K): joint k's subtree
    k = len(joints)
    summed = (np.transpose(weighted, (0, 2, 1)).reshape(3 * m, n) @ sub).reshape(m, 3, k)
    moment = np.transpose(summed, (0, 2, 1)) - (weights @ sub)[..., None] * pos[joints]
    # 3. d v / d d_{k,i} = G_k[:, i] x moment_k = sum_b moment_k[b] E_k[b, :, i], with E_k the
    #    cross product's tensor turned by G_k: one batched product over the joints (K of them,
    #    not M x K small crosses); the translation's derivative is the identity.
    turned = np.einsum("cab,kai->kbci", _LEVI_CIVITA, rots[joints]).reshape(k, 3, 9)
    blocks = np.transpose(moment, (1, 0, 2)) @ turned  # (K, M, 3 components x 3 axes)
    dv = np.empty((m, 3, 3 + 3 * k))
    dv[:, :, :3] = np.eye(3)
    dv[:, :, 3:] = np.transpose(blocks.reshape(k, m, 3, 3), (1, 2, 0, 3)).reshape(m, 3, 3 * k)
    return v + translation, dv


def projected_rows(v: np.ndarray, dv: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pinhole projection's pixel derivatives from camera-space points v (M, 3) and their
    derivatives dv (M, 3, n): (d x (M, n), d y (M, n)), term by term (no M small products)."""
    z = np.maximum(v[:, 2], 1e-6)
    ax, ay = K[0, 0] / z, K[1, 1] / z
    return (ax[:, None] * dv[:, 0] - (ax * v[:, 0] / z)[:, None] * dv[:, 2],
            ay[:, None] * dv[:, 1] - (ay * v[:, 1] / z)[:, None] * dv[:, 2])


class _OutlineFit:
    """The least-squares problem of one image, over x = (translation (3,), a rotation vector
    (3,) per corrected joint): the segmentation's signed distance at the outline vertices,
    the keypoints' pixel offsets from the fit, and the prior on the corrections."""

    def __init__(self, model: HandModel, rest: RestHand, quats: np.ndarray,
                 translation: np.ndarray, keypoints: np.ndarray, K: np.ndarray, seg: np.ndarray,
                 joints: np.ndarray):
        self.model, self.rest, self.K, self.joints = model, rest, K, joints
        self.local0 = lbs.quat_to_rotmat(np.asarray(quats, np.float64))
        self.translation = np.asarray(translation, np.float64)
        self.sdf = _signed_distance(seg)
        self.gy, self.gx = np.gradient(self.sdf)
        self.subtree = _subtree(np.asarray(model.parents))
        self.n = 3 + 3 * len(joints)
        # The keypoints are anchored where the fit put them (within ~2 px of the detections): a
        # segmentation that bleeds into a sleeve must not drag the hand off its landmarks.
        self.kp_weights = np.eye(model.num_joints)[model.keypoint_joints]
        self.kp0 = lbs.project(keypoints, K)
        self.prior_rows = np.zeros((self.n - 3, self.n))
        self.prior_rows[:, 3:] = PRIOR_PX_PER_RAD * np.eye(self.n - 3)

    def posed(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x (n,) -> (local rotations (J, 3, 3), translation (3,))."""
        rotvecs = np.zeros((self.model.num_joints, 3))
        rotvecs[self.joints] = x[3:].reshape(-1, 3)
        return self.local0 @ lbs.rotvec_to_rotmat(rotvecs), self.translation + x[:3]

    def vertices(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x (n,) -> (the posed mesh's vertices (V, 3), its quats (J, 4), translation (3,))."""
        local, t = self.posed(x)
        quats = lbs.rotmat_to_quat(local)
        return self.model.pose(self.rest, quats, t)[0], quats, t

    def outline(self, x: np.ndarray) -> np.ndarray:
        """The vertices on the outline of the mesh posed by x, within the image: (O,) indices."""
        h, w = self.sdf.shape
        cur, _, _ = self.vertices(x)
        sil = silhouette(cur, self.model.faces, self.K, w, h)
        edge = cv2.distanceTransform((sil > 0).astype(np.uint8), cv2.DIST_L2, 3)
        px = lbs.project(cur, self.K)
        inside = (px[:, 0] >= 0) & (px[:, 0] < w - 1) & (px[:, 1] >= 0) & (px[:, 1] < h - 1)
        ix = np.clip(px.astype(int), 0, [w - 1, h - 1])
        return np.flatnonzero(inside & (edge[ix[:, 1], ix[:, 0]] <= 1.5))

    def _points(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (np.concatenate([self.rest.vertices[idx], self.rest.keypoints]),
                np.concatenate([self.model.weights[idx], self.kp_weights]))

    def _stack(self, x: np.ndarray, d: np.ndarray, q_kp: np.ndarray, clip: float) -> np.ndarray:
        return np.concatenate([np.clip(d, -clip, clip),
                               KEYPOINT_WEIGHT * (q_kp - self.kp0).ravel(), PRIOR_PX_PER_RAD * x[3:]])

    def residual(self, x: np.ndarray, idx: np.ndarray, clip: float) -> np.ndarray:
        """x (n,), outline vertices idx (O,) -> residuals (O + 42 + n - 3,) in pixels, the
        outline's clipped at clip."""
        local, t = self.posed(x)
        points, weights = self._points(idx)
        rots, pos = lbs.forward_kinematics(local, self.rest.joints, self.model.parents)
        q = lbs.project(lbs.skin(points, weights, rots, pos, self.rest.joints) + t, self.K)
        return self._stack(x, _sample(self.sdf, q[:len(idx)]), q[len(idx):], clip)

    def linearised(self, x: np.ndarray, idx: np.ndarray, clip: float) -> tuple[np.ndarray, np.ndarray]:
        """x (n,), idx (O,), clip -> (residuals as residual() gives, their Jacobian (O + 42 + n - 3, n))."""
        local, t = self.posed(x)
        points, weights = self._points(idx)
        v, dv = skinned_jacobian(local, t, self.rest.joints, self.model.parents, points, weights,
                                 self.subtree, self.joints)
        q = lbs.project(v, self.K)
        m = len(idx)
        d = _sample(self.sdf, q[:m])
        dx, dy = projected_rows(v, dv, self.K)
        # The outline's rows: the pixel's derivative along the distance field's gradient.
        live = np.abs(d) < clip
        gx, gy = _sample(self.gx, q[:m]) * live, _sample(self.gy, q[:m]) * live
        keypoint_rows = np.stack([dx[m:], dy[m:]], axis=1).reshape(-1, self.n)  # x, y per keypoint
        jac = np.vstack([gx[:, None] * dx[:m] + gy[:, None] * dy[:m],
                         KEYPOINT_WEIGHT * keypoint_rows, self.prior_rows])
        return self._stack(x, d, q[m:], clip), jac


# Not scipy's least_squares: MINPACK's step schedule moves the refinement's figures (docs/texture.md,
# step 7); pose/solver.py's loop is compiled with the keypoint residual inlined.
def levenberg_marquardt(residual: Callable[[np.ndarray], np.ndarray],
                        linearised: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
                        x: np.ndarray, iterations: int) -> np.ndarray:
    """Levenberg-Marquardt with Marquardt's diagonal damping from x (n,).

    residual(x) -> (m,); linearised(x) -> (residual (m,), Jacobian (m, n)), asked again only
    where a step was taken. At most `iterations` steps are tried; it stops at a step below
    MIN_STEP. Returns the last x taken.
    """
    lam = 1e-2
    r, jac = linearised(x)
    for _ in range(iterations):
        a = jac.T @ jac
        step = -np.linalg.solve(a + lam * np.diag(np.diag(a) + 1e-9), jac.T @ r)
        if np.abs(step).max() < MIN_STEP:
            break
        r_new = residual(x + step)
        if r_new @ r_new < r @ r:
            x, lam = x + step, lam / 3
            r, jac = linearised(x)
        else:
            lam *= 8
    return x


@dataclass(frozen=True)
class Refinement:
    vertices: np.ndarray  # (V, 3) camera space, metres
    quats: np.ndarray  # (J, 4) local joint rotations (x, y, z, w)
    translation: np.ndarray  # (3,)
    mask: np.ndarray | None  # (H, W) uint8: the segmentation where trusted, else None
    improved: bool  # False: the pose given, unchanged


def refine_pose(model: HandModel, rest: RestHand, quats: np.ndarray, translation: np.ndarray,
                K: np.ndarray, image: np.ndarray, joints: np.ndarray, rounds: int = 2,
                iterations: int = 5, crop_px: int = MAX_CROP_PX) -> Refinement:
    """A posed hand, tightened on the hand's silhouette in image.

    quats: (J, 4) local joint rotations (x, y, z, w); translation: (3,) metres; K: (3, 3);
    image: (H, W, 3) uint8 BGR; joints: the joints that may be corrected (the articulation's
    moving joints: the others are never streamed or animated, so a correction there would be
    lost on the way to the viewer); rounds: times the outline vertices are picked anew (two:
    a third left the demo's mesh error and texture PSNR as they were; the first round's outline
    residuals clipped at MAX_RESIDUAL_PX, the later ones' at TIGHT_RESIDUAL_PX),
    iterations: Levenberg-Marquardt steps per round (8 left the samples' mesh error as 5 does,
    at more CPU), crop_px: the segmentation's resolution
    (segment). The mask is the segmentation where it agrees with the (refined) silhouette, for
    the texture's distance-from-the-outline weight.
    """
    # 1. The fitted mesh's silhouette seeds the segmentation; a poor one leaves the pose alone.
    h, w = image.shape[:2]
    translation = np.asarray(translation, np.float64)
    vertices, keypoints = model.pose(rest, quats, translation)
    prior = silhouette(vertices, model.faces, K, w, h)
    seg = segment(image, prior, crop_px=crop_px)
    if seg is None or _iou(seg, prior) < 0.5:
        return Refinement(vertices, np.asarray(quats), translation, None, False)
    # 2. Per round, the outline vertices as the mesh now lies, then the solver's steps.
    fit = _OutlineFit(model, rest, quats, translation, keypoints, K, seg, np.asarray(joints, np.intp))
    x = np.zeros(fit.n)
    for round_ in range(rounds):
        outline = fit.outline(x)
        if len(outline) < MIN_OUTLINE:
            break
        clip = MAX_RESIDUAL_PX if round_ == 0 else TIGHT_RESIDUAL_PX
        x = levenberg_marquardt(partial(fit.residual, idx=outline, clip=clip),
                                partial(fit.linearised, idx=outline, clip=clip), x, iterations)
    # 3. Kept only if the overlap with the segmentation grew.
    refined, refined_quats, t = fit.vertices(x)
    after = silhouette(refined, model.faces, K, w, h)
    grow = np.ones((5, 5), np.uint8)
    if _iou(after, seg) <= _iou(prior, seg):
        return Refinement(vertices, np.asarray(quats), translation, seg & cv2.dilate(prior, grow),
                          False)
    return Refinement(refined, refined_quats, t, seg & cv2.dilate(after, grow), True)


def tracked_pose(frame: PoseFrame) -> tuple[np.ndarray, np.ndarray]:
    """A tracked frame's (quats (J, 4), translation (3,)); ValueError for a lost frame."""
    if frame.quats is None or frame.translation is None:
        raise ValueError(f"frame {frame.index} holds no pose (not tracked)")
    return frame.quats, frame.translation


def refined_pose(model: HandModel, rest: RestHand, K: np.ndarray, joints: np.ndarray,
                 image: np.ndarray, quats: np.ndarray, translation: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray] | None:
    """refine_pose's (quats (J, 4), translation (3,)) where it improved the fit, else None: all
    that a pool's worker sends back (module-level, so that it pickles)."""
    r = refine_pose(model, rest, quats, translation, K, image, joints)
    return (r.quats, r.translation) if r.improved else None


def _correction(frame: PoseFrame, quats: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """(3J + 3,): each joint's rotation from the frame's to the refined one (quats, translation)
    as a rotation vector (R <- R exp([d]x)), then the translation's shift."""
    quats0, translation0 = tracked_pose(frame)
    rel = np.transpose(lbs.quat_to_rotmat(quats0), (0, 2, 1)) @ lbs.quat_to_rotmat(quats)
    return np.concatenate([Rotation.from_matrix(rel).as_rotvec().ravel(), translation - translation0])


def _carried(frames: list[PoseFrame], samples: dict[int, np.ndarray], every: int) -> list[PoseFrame]:
    """frames with the corrections samples {position: correction} carried to them: interpolated
    between two at most 2 * every apart, else held from the nearest within every; never across
    a lost frame."""
    keys = np.array(sorted(samples))
    # Corrections are carried within a tracked stretch only: a hand found again may sit anew.
    stretch = np.cumsum([not f.tracked for f in frames])
    out = []
    for i, f in enumerate(frames):
        j = int(np.searchsorted(keys, i))  # keys[j - 1] < i <= keys[j]
        a = int(keys[j - 1]) if j > 0 and stretch[keys[j - 1]] == stretch[i] else None
        b = int(keys[j]) if j < len(keys) and stretch[keys[j]] == stretch[i] else None
        if b is not None and b == i:
            c = samples[i]
        elif a is not None and b is not None and b - a <= 2 * every:
            c = samples[a] + (i - a) / (b - a) * (samples[b] - samples[a])
        else:
            near = min((k for k in (a, b) if k is not None), key=lambda k: abs(k - i), default=None)
            if not f.tracked or near is None or abs(near - i) > every:
                out.append(f)
                continue
            c = samples[near]
        quats, translation = tracked_pose(f)
        quats = lbs.rotmat_to_quat(lbs.quat_to_rotmat(quats) @ lbs.rotvec_to_rotmat(c[:-3].reshape(-1, 3)))
        out.append(replace(f, quats=quats, translation=translation + c[-3:]))
    return out


def refine_track(model: HandModel, rest: RestHand, K: np.ndarray, images: Iterable[np.ndarray],
                 frames: list[PoseFrame], joints: np.ndarray, every: int = 6,
                 progress: Callable[[int, int], None] | None = None,
                 also: Callable[[PoseFrame, np.ndarray], bool] | None = None,
                 pool: Executor | None = None) -> tuple[list[PoseFrame], int]:
    """Recording-long refinement: (frames with corrected poses, refinements kept).

    images: the recording's frames in order, (H, W, 3) uint8 BGR, one per PoseFrame of frames;
    joints: as for refine_pose. The tracked frames whose index is a multiple of `every` are
    refined, and those for which also(frame, image) is true (called on every tracked frame in
    order: the texture's key frames, see vrmi.texture.keyframes.KeyFrameChooser.pick); the
    corrections of those improved (per joint R <- R exp([d]x), and the translation) are
    interpolated in time over the frames between two of them, and held for up to `every`
    frames before the first and after the last of a tracked stretch. Frames farther from a kept
    refinement, and lost frames, stay as they are. A frame the motion prior filled (no
    detection: the hand hidden or blurred) is neither refined nor offered to also; it takes the
    corrections around it. progress(done, total) is called after each frame read. pool: an
    executor (processes: the refinement is Python) that refines the frames side by side, at
    most IN_FLIGHT at a time; None: one after another, here. Either way the result is the same
    (segment seeds GrabCut per frame).
    """
    samples: dict[int, np.ndarray] = {}  # position in frames -> correction (3J + 3,)
    pending: deque[tuple[int, PoseFrame, Future]] = deque()

    def settle(limit: int) -> None:
        """Wait for the oldest refinements until at most limit are out."""
        while len(pending) > limit:
            i, f, done = pending.popleft()
            got = done.result()
            if got is not None:
                samples[i] = _correction(f, *got)

    count = 0
    for i, (f, image) in enumerate(zip(frames, images)):
        count += 1
        if progress:
            progress(count, len(frames))
        if not f.tracked or f.filled:  # filled: the hand was not detected there, its pose is a guess
            continue
        picked = also is not None and also(f, image)  # asked of every tracked frame
        if f.index % every and not picked:
            continue
        task = (model, rest, K, joints, image, *tracked_pose(f))
        if pool is None:
            got = refined_pose(*task)
            if got is not None:
                samples[i] = _correction(f, *got)
        else:
            pending.append((i, f, pool.submit(refined_pose, *task)))
            settle(IN_FLIGHT)
    settle(0)
    if count != len(frames):
        raise VrmiError(f"the recording gave {count} frames on a second read, {len(frames)} on the first")
    if not samples:
        return list(frames), 0
    return _carried(frames, samples, every), len(samples)
