"""Where the posed mesh lies in the image: its pixel box, depth map and silhouette.

One ray per pixel of the hand's box (Open3D RaycastingScene) gives the depth
of the mesh at each pixel centre; the silhouette is where a ray hits.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from vrmi.hand.lbs import project


def pixel_box(vertices: np.ndarray, K: np.ndarray, width: int, height: int,
              pad: int = 2) -> tuple[int, int, int, int]:
    """Pixel box (x0, y0, x1, y1) around the projected mesh, pad pixels wider, inside the image."""
    front = vertices[vertices[:, 2] > 1e-3]
    if len(front) == 0:
        return 0, 0, 0, 0
    px = project(front, K)
    x0, y0 = np.clip(np.floor(px.min(0)).astype(int) - pad, 0, [width, height])
    x1, y1 = np.clip(np.ceil(px.max(0)).astype(int) + pad, 0, [width, height])
    return int(x0), int(y0), int(x1), int(y1)


def depth_map(vertices: np.ndarray, faces: np.ndarray, K: np.ndarray, width: int,
              height: int) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """Depth of the posed mesh at each pixel centre of its box: ((h, w) float32 z, inf off the
    mesh; the box x0, y0, x1, y1).

    One ray per pixel of the hand's box (Open3D RaycastingScene), not per texel: at 1024^2 the
    seen texels outnumber the hand's pixels about 8 to 1.
    """
    import open3d as o3d

    x0, y0, x1, y1 = box = pixel_box(vertices, K, width, height)
    if x1 <= x0 or y1 <= y0:  # the mesh is not in the image
        return np.full((max(y1 - y0, 1), max(x1 - x0, 1)), np.inf, np.float32), (
            x0, y0, max(x1, x0 + 1), max(y1, y0 + 1))
    u, v = np.meshgrid(np.arange(x0, x1, dtype=np.float32) + 0.5,
                       np.arange(y0, y1, dtype=np.float32) + 0.5)
    rays = np.zeros(u.shape + (6,), np.float32)
    rays[..., 3] = (u - K[0, 2]) / K[0, 0]
    rays[..., 4] = (v - K[1, 2]) / K[1, 1]
    rays[..., 5] = 1
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(_tensor(vertices.astype(np.float32)), _tensor(faces.astype(np.uint32)))
    # Ray directions have z = 1, so the hit distance along them is the depth.
    return scene.cast_rays(_tensor(rays), nthreads=0)["t_hit"].numpy(), box


def _tensor(array: np.ndarray) -> Any:
    """An Open3D tensor holding a copy of array."""
    import open3d as o3d

    return o3d.core.Tensor(array)  # type: ignore[call-overload]  # the stubs lack the 1-argument form


def silhouette(vertices: np.ndarray, faces: np.ndarray, K: np.ndarray, width: int,
               height: int) -> np.ndarray:
    """(H, W) uint8 mask (255 on the hand) of the posed mesh: the pixels whose centre ray hits it."""
    depth, (x0, y0, x1, y1) = depth_map(vertices, faces, K, width, height)
    mask = np.zeros((height, width), np.uint8)
    mask[y0:y1, x0:x1] = np.isfinite(depth) * np.uint8(255)
    return mask
