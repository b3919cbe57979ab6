"""The per-frame fit, compiled: keypoints, exact Jacobian and Levenberg-Marquardt.

Posing the skeleton in numpy costs about a hundred array calls, whatever the
batch; a frame's fit needs several such evaluations, which made the fit cost
half of what MediaPipe does. Here the same mathematics runs in one compiled
call per frame (numba, cached on disk after the first run):

- the articulated skeleton of hand/articulation.py and hand/lbs.py
  (local rotations from the root rotation vector and the finger DoFs, forward
  kinematics, keypoints attached to their joints); tests check it against them;
- derivatives: a revolute DoF about world axis w through joint centre c moves
  each keypoint x it carries by w x (x - c) per radian; the root's rotation
  vector enters through SO(3)'s left Jacobian; translation is the identity;
- residuals (pixels): reprojection (each keypoint's weighted by how far its
  detection can be trusted), world-landmark agreement, rest prior;
- projected Levenberg-Marquardt with Marquardt's diagonal damping.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _rodrigues(axis, angle):
    k = np.zeros((3, 3))
    k[0, 1], k[0, 2], k[1, 0] = -axis[2], axis[1], axis[2]
    k[1, 2], k[2, 0], k[2, 1] = -axis[0], -axis[1], axis[0]
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


@njit(cache=True)
def _cross(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


@njit(cache=True)
def keypoints_jacobian(params, parents, rest_joints, kp_local, attach, dof_joint, dof_axis,
                       carries, root):
    """params (P,) -> (keypoints (21, 3) camera space, jacobian (P, 21, 3)).

    kp_local: (21, 3) rest keypoint minus its attach joint's rest position;
    carries: (D, 21) 1 where DoF d's joint is the keypoint's joint or above it.
    """
    n_joints = parents.shape[0]
    n_dof = dof_joint.shape[0]
    local = np.zeros((n_joints, 3, 3))
    for j in range(n_joints):
        local[j] = np.eye(3)
    theta = params[0:3]
    angle = np.sqrt(theta @ theta)
    axis = theta / angle if angle > 1e-12 else np.array([1.0, 0.0, 0.0])
    local[root] = _rodrigues(axis, angle)
    dof_r = np.zeros((n_dof, 3, 3))
    for d in range(n_dof):
        dof_r[d] = _rodrigues(dof_axis[d], params[6 + d])
        local[dof_joint[d]] = dof_r[d] @ local[dof_joint[d]]  # later DoFs turn earlier ones
    rots = np.zeros((n_joints, 3, 3))
    pos = np.zeros((n_joints, 3))
    for j in range(n_joints):
        p = parents[j]
        if p < 0:
            rots[j] = local[j]
            pos[j] = rest_joints[j]
        else:
            rots[j] = rots[p] @ local[j]
            pos[j] = pos[p] + rots[p] @ (rest_joints[j] - rest_joints[p])
    n_kp = attach.shape[0]
    x = np.zeros((n_kp, 3))
    for k in range(n_kp):
        x[k] = rots[attach[k]] @ kp_local[k] + pos[attach[k]]
    jac = np.zeros((params.shape[0], n_kp, 3))
    later = np.eye(3)
    for d in range(n_dof - 1, -1, -1):
        if d == n_dof - 1 or dof_joint[d + 1] != dof_joint[d]:
            later = np.eye(3)
        else:
            later = later @ dof_r[d + 1]
        j = dof_joint[d]
        w = rots[parents[j]] @ (later @ dof_axis[d])
        for k in range(n_kp):
            if carries[d, k]:
                jac[6 + d, k] = _cross(w, x[k] - pos[j])
    # Root: d(R y) = [J_l d theta] x (R y).
    kt = np.zeros((3, 3))
    kt[0, 1], kt[0, 2], kt[1, 0] = -theta[2], theta[1], theta[2]
    kt[1, 2], kt[2, 0], kt[2, 1] = -theta[0], -theta[1], theta[0]
    if angle < 1e-8:
        jl = np.eye(3) + 0.5 * kt
    else:
        jl = (np.eye(3) + (1 - np.cos(angle)) / angle**2 * kt
              + (angle - np.sin(angle)) / angle**3 * (kt @ kt))
    for i in range(3):
        col = jl[:, i].copy()
        for k in range(n_kp):
            jac[i, k] = _cross(col, x[k] - pos[root])
            jac[3 + i, k, i] = 1.0
    for k in range(n_kp):
        x[k] += params[3:6]
    return x, jac


@njit(cache=True)
def residuals(params, kp2d, w2d, world_rel, use_world, K, w_world, w_prior, parents,
              rest_joints, kp_local, attach, dof_joint, dof_axis, carries, root):
    x, jx = keypoints_jacobian(params, parents, rest_joints, kp_local, attach, dof_joint,
                               dof_axis, carries, root)
    return terms(x, jx, params, kp2d, w2d, world_rel, use_world, K, w_world, w_prior)


@njit(cache=True)
def terms(x, jx, params, kp2d, w2d, world_rel, use_world, K, w_world, w_prior):
    """The residuals and their Jacobian (P, R) from the posed keypoints x (21, 3) and theirs;
    w2d (21,) scales each keypoint's reprojection residual."""
    n_p = params.shape[0]
    n_kp = x.shape[0]
    n_prior = n_p - 6
    n_res = 2 * n_kp + (3 * n_kp if use_world else 0) + n_prior
    r = np.zeros(n_res)
    jr = np.zeros((n_p, n_res))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    for k in range(n_kp):
        z = max(x[k, 2], 1e-6)
        w = w2d[k]
        r[2 * k] = w * (fx * x[k, 0] / z + cx - kp2d[k, 0])
        r[2 * k + 1] = w * (fy * x[k, 1] / z + cy - kp2d[k, 1])
        for p in range(n_p):
            d = jx[p, k]
            jr[p, 2 * k] = w * fx * (d[0] / z - x[k, 0] * d[2] / (z * z))
            jr[p, 2 * k + 1] = w * fy * (d[1] / z - x[k, 1] * d[2] / (z * z))
    o = 2 * n_kp
    if use_world:
        for k in range(n_kp):
            for c in range(3):
                r[o + 3 * k + c] = w_world * (x[k, c] - x[0, c] - world_rel[k, c])
                for p in range(n_p):
                    jr[p, o + 3 * k + c] = w_world * (jx[p, k, c] - jx[p, 0, c])
        o += 3 * n_kp
    for i in range(n_prior):
        r[o + i] = w_prior * params[6 + i]
        jr[6 + i, o + i] = w_prior
    return r, jr


@njit(cache=True)
def levenberg_marquardt(x0, lower, upper, iterations, tol, kp2d, w2d, world_rel, use_world, K,
                        w_world, w_prior, parents, rest_joints, kp_local, attach, dof_joint,
                        dof_axis, carries, root):
    """Projected LM from x0 (P,) within [lower, upper] -> (x, cost)."""
    x = np.minimum(np.maximum(x0, lower), upper)
    r, jr = residuals(x, kp2d, w2d, world_rel, use_world, K, w_world, w_prior, parents,
                      rest_joints, kp_local, attach, dof_joint, dof_axis, carries, root)
    cost = r @ r
    lam = 1e-3
    n = x.shape[0]
    for _ in range(iterations):
        h = jr @ jr.T
        g = jr @ r
        a = h.copy()
        for i in range(n):
            a[i, i] += lam * (h[i, i] + 1e-9)
        step = np.linalg.solve(a, g)
        x_new = np.minimum(np.maximum(x - step, lower), upper)
        r_new, jr_new = residuals(x_new, kp2d, w2d, world_rel, use_world, K, w_world, w_prior,
                                  parents, rest_joints, kp_local, attach, dof_joint, dof_axis,
                                  carries, root)
        c_new = r_new @ r_new
        if c_new < cost:
            gain = cost - c_new
            x, r, jr, cost = x_new, r_new, jr_new, c_new
            lam = max(lam / 3, 1e-7)
            if gain < tol * cost:
                break
        else:
            lam *= 8
    return x, cost
