"""Model-independent geometry shared by the hand builders."""

from __future__ import annotations

import numpy as np


def canonical_frame(wrist: np.ndarray, index_mcp: np.ndarray, middle_mcp: np.ndarray,
                    little_mcp: np.ndarray, side: str) -> np.ndarray:
    """Rotation (3, 3) whose rows are the model frame's axes in the source frame.

    +y points from the wrist to the middle MCP, +z out of the back of the hand,
    +x = y x z. The back of a right hand faces (little - wrist) x (index - wrist);
    a left hand is its mirror image, so the sign flips.
    """
    y = middle_mcp - wrist
    y = y / np.linalg.norm(y)
    z = np.cross(little_mcp - wrist, index_mcp - wrist)
    if side == "left":
        z = -z
    z = z - y * (z @ y)
    z = z / np.linalg.norm(z)
    return np.stack([np.cross(y, z), y, z])


def fingertip_vertices(vertices: np.ndarray, weights: np.ndarray,
                       finger_joints: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """(5,) index of the vertex furthest along each distal bone among its vertices."""
    tips = []
    for distal, middle in zip(finger_joints[:, 2], finger_joints[:, 1]):
        direction = joints[distal] - joints[middle]
        on_bone = np.flatnonzero(weights[:, distal] > 0.5)
        tips.append(on_bone[np.argmax((vertices[on_bone] - joints[distal]) @ direction)])
    return np.asarray(tips, dtype=np.int64)


def split_uv_seams(faces: np.ndarray, uv_faces: np.ndarray,
                   uv_coords: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Duplicate vertices where a vertex carries several texture coordinates.

    faces, uv_faces: (F, 3) vertex and texture-coordinate indices per corner;
    uv_coords: (T, 2). Returns (source vertex of each new vertex (V',),
    new faces (F, 3), uv of each new vertex (V', 2)).
    """
    corners = np.stack([faces.ravel(), uv_faces.ravel()], axis=1)
    pairs, inverse = np.unique(corners, axis=0, return_inverse=True)
    return pairs[:, 0], inverse.reshape(faces.shape).astype(np.int32), uv_coords[pairs[:, 1]]


def pack_uvs_square(uvs: np.ndarray, margin: float = 0.01) -> np.ndarray:
    """Scale and move a UV island uniformly so it fills the unit square.

    uvs: (V, 2) in OpenGL convention (v up) -> (V, 2) in glTF convention
    (v down), as textures are stored top row first.
    """
    lo, hi = uvs.min(axis=0), uvs.max(axis=0)
    size = (hi - lo).max()
    packed = (uvs - lo) / size * (1 - 2 * margin) + margin
    packed += (1 - 2 * margin - (hi - lo) / size * (1 - 2 * margin)) / 2  # centre
    packed[:, 1] = 1.0 - packed[:, 1]
    return packed.astype(np.float32)


def linear_shape_space(samples: np.ndarray, num_components: int) -> tuple[np.ndarray, np.ndarray]:
    """PCA of shape samples into a MANO-like linear space.

    samples: (S, N, 3) points of S shapes -> (mean (N, 3), dirs (N, 3, B)),
    each direction scaled by its standard deviation, so coefficients are
    ~N(0, 1) over the sampled population.
    """
    flat = samples.reshape(len(samples), -1)
    mean = flat.mean(axis=0)
    _, sing, vt = np.linalg.svd(flat - mean, full_matrices=False)
    std = sing[:num_components] / np.sqrt(len(samples) - 1)
    dirs = (vt[:num_components] * std[:, None]).T.reshape(samples.shape[1], 3, num_components)
    return mean.reshape(-1, 3), dirs
