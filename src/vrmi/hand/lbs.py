"""Linear blend skinning as pure numpy functions.

Conventions (shared by every stage of vrmi):
- metres; right-handed coordinates;
- quaternions are (x, y, z, w), scalar last, as in glTF and scipy;
- a joint's local rotation acts in a frame parallel to the model's rest frame,
  about the joint's rest position (the smplx convention), so the rest pose is
  all-identity and glTF bind matrices are pure translations.

Leading dimensions written ``...`` are batch dimensions: every function here
broadcasts over them, which lets the pose fitter evaluate many parameter
vectors (a finite-difference Jacobian) in one call.
"""

from __future__ import annotations

import functools

import numpy as np


def quat_to_rotmat(quats: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (x, y, z, w) -> (..., 3, 3) rotation matrices."""
    q = quats / np.linalg.norm(quats, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    out = np.empty(q.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - z * w)
    out[..., 0, 2] = 2 * (x * z + y * w)
    out[..., 1, 0] = 2 * (x * y + z * w)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - x * w)
    out[..., 2, 0] = 2 * (x * z - y * w)
    out[..., 2, 1] = 2 * (y * z + x * w)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def rotmat_to_quat(rotmats: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) quaternions (x, y, z, w), w >= 0."""
    from scipy.spatial.transform import Rotation

    shape = rotmats.shape[:-2]
    q = Rotation.from_matrix(rotmats.reshape(-1, 3, 3)).as_quat()
    q *= np.where(q[:, 3:] < 0, -1.0, 1.0)
    return q.reshape(shape + (4,))


def axis_angle_to_rotmat(axes: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Rodrigues' formula.

    axes: (..., 3) unit axes; angles: (...) radians -> (..., 3, 3).
    """
    x, y, z = np.moveaxis(axes, -1, 0)
    c, s = np.cos(angles), np.sin(angles)
    t = 1 - c
    out = np.empty(np.broadcast(x, angles).shape + (3, 3))
    out[..., 0, 0] = c + x * x * t
    out[..., 0, 1] = x * y * t - z * s
    out[..., 0, 2] = x * z * t + y * s
    out[..., 1, 0] = y * x * t + z * s
    out[..., 1, 1] = c + y * y * t
    out[..., 1, 2] = y * z * t - x * s
    out[..., 2, 0] = z * x * t - y * s
    out[..., 2, 1] = z * y * t + x * s
    out[..., 2, 2] = c + z * z * t
    return out


def rotvec_to_rotmat(rotvecs: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors (axis * angle) -> (..., 3, 3)."""
    angle = np.linalg.norm(rotvecs, axis=-1)
    safe = np.where(angle > 1e-12, angle, 1.0)
    axis = rotvecs / safe[..., None]
    axis = np.where((angle > 1e-12)[..., None], axis, np.array([1.0, 0.0, 0.0]))
    return axis_angle_to_rotmat(axis, angle)


def shaped_rest(
    template: np.ndarray, shapedirs: np.ndarray, betas: np.ndarray, scale: float = 1.0
) -> np.ndarray:
    """Rest points of one shape.

    template: (N, 3); shapedirs: (N, 3, B); betas: (B,) -> (N, 3), scaled about
    the origin (the wrist).
    """
    return scale * (template + shapedirs @ betas)


@functools.lru_cache(maxsize=16)
def _tree_levels(parents_bytes: bytes) -> tuple[np.ndarray, ...]:
    """Joints grouped by depth in the tree, so each depth is one batched matmul."""
    parents = np.frombuffer(parents_bytes, dtype=np.int64)
    depths: list[int] = []
    for p in parents:
        depths.append(0 if p < 0 else depths[p] + 1)
    depth = np.asarray(depths)
    return tuple(np.flatnonzero(depth == d) for d in range(depth.max() + 1))


def forward_kinematics(
    local_rotmats: np.ndarray, rest_joints: np.ndarray, parents: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Chain local rotations down the kinematic tree.

    local_rotmats: (..., J, 3, 3); rest_joints: (J, 3); parents: (J,) with
    parents[j] < j and -1 for the root.
    Returns (rotations (..., J, 3, 3), posed joint positions (..., J, 3)) in the
    model frame: joint j maps a rest point x to rotations[j] @ (x - rest_joints[j])
    + positions[j].
    """
    parents = np.asarray(parents, dtype=np.int64)
    rots = np.empty_like(local_rotmats)
    pos = np.empty(local_rotmats.shape[:-2] + (3,))
    levels = _tree_levels(parents.tobytes())
    roots = levels[0]
    rots[..., roots, :, :] = local_rotmats[..., roots, :, :]
    pos[..., roots, :] = rest_joints[roots]
    for joints in levels[1:]:
        par = parents[joints]
        rots[..., joints, :, :] = rots[..., par, :, :] @ local_rotmats[..., joints, :, :]
        offset = rest_joints[joints] - rest_joints[par]
        pos[..., joints, :] = pos[..., par, :] + np.einsum("...jab,jb->...ja", rots[..., par, :, :], offset)
    return rots, pos


def transform_attached(
    rots: np.ndarray,
    positions: np.ndarray,
    rest_joints: np.ndarray,
    points: np.ndarray,
    joint_of_point: np.ndarray,
) -> np.ndarray:
    """Move points rigidly attached to one joint each (fingertips, markers).

    rots: (..., J, 3, 3) and positions: (..., J, 3) from forward_kinematics;
    points: (K, 3) rest positions; joint_of_point: (K,) -> (..., K, 3).
    """
    local = points - rest_joints[joint_of_point]
    r = rots[..., joint_of_point, :, :]
    return np.einsum("...kij,kj->...ki", r, local) + positions[..., joint_of_point, :]


def skin(
    rest_vertices: np.ndarray,
    weights: np.ndarray,
    rots: np.ndarray,
    positions: np.ndarray,
    rest_joints: np.ndarray,
) -> np.ndarray:
    """Linear blend skinning of one pose.

    rest_vertices: (V, 3); weights: (V, J), rows sum to 1; rots (J, 3, 3) and
    positions (J, 3) from forward_kinematics -> posed vertices (V, 3).
    """
    # Blend the per-joint affine maps x -> R x + (p - R j_rest) in one matmul.
    affine = np.concatenate(
        [rots.reshape(-1, 9), positions - np.einsum("jab,jb->ja", rots, rest_joints)], axis=1
    )
    blended = weights @ affine  # (V, 12)
    r = blended[:, :9].reshape(-1, 3, 3)
    return np.einsum("vab,vb->va", r, rest_vertices) + blended[:, 9:]


def project(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole projection. points: (..., 3) camera space (z forward) -> (..., 2) pixels."""
    z = points[..., 2:3]
    uv = points[..., :2] / np.where(np.abs(z) > 1e-9, z, 1e-9)
    return uv * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
