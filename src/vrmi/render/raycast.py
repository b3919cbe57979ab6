"""A CPU renderer by ray casting (Open3D RaycastingScene).

Casting one ray per pixel against the posed mesh gives, per pixel, the face
hit and its barycentric coordinates: enough for textured, shaded images
(the synthetic sample) and for texture visibility (which texel each pixel sees).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

if TYPE_CHECKING:
    import open3d as o3d


def open3d_tensor(array: np.ndarray) -> o3d.core.Tensor:
    """A float32 (points, rays) or uint32 (triangles) array as a new Open3D tensor on the CPU."""
    import open3d as o3d

    # Spelled out because Open3D's type stubs drop Tensor's defaults (the array's dtype, the CPU).
    dtype = o3d.core.float32 if array.dtype == np.float32 else o3d.core.uint32
    return o3d.core.Tensor(array, dtype, o3d.core.Device("CPU:0"))


@dataclass(frozen=True)
class Raster:
    """Per-pixel hits of one view. Background pixels have face -1."""

    face: np.ndarray  # (H, W) int64 face index, -1 where no hit
    bary: np.ndarray  # (H, W, 3) barycentric weights of the face's 3 corners
    depth: np.ndarray  # (H, W) float32 z in camera space (metres), inf where no hit

    @property
    def mask(self) -> np.ndarray:
        return self.face >= 0

    def interpolate(self, faces: np.ndarray, values: np.ndarray) -> np.ndarray:
        """Per-vertex values (V, C) -> per-pixel values (H, W, C), 0 off the mesh."""
        f = np.where(self.mask, self.face, 0)
        corner = values[faces[f]]  # (H, W, 3, C)
        out = np.einsum("hwk,hwkc->hwc", self.bary, corner)
        out[~self.mask] = 0
        return out


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3), (F, 3) -> (V, 3) unit normals, area-weighted."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)


class RayCaster:
    """Casts a fixed pinhole camera's rays against a triangle mesh."""

    def __init__(self, K: np.ndarray, width: int, height: int):
        import open3d as o3d

        self._o3d = o3d
        u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
        dirs = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
        rays = np.concatenate([np.zeros_like(dirs), dirs], axis=-1).astype(np.float32)
        self._rays = open3d_tensor(rays)
        self.width, self.height = width, height

    def cast(self, vertices: np.ndarray, faces: np.ndarray) -> Raster:
        """vertices: (V, 3) camera space (x right, y down, z forward); faces (F, 3)."""
        o3d = self._o3d
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            open3d_tensor(vertices.astype(np.float32)), open3d_tensor(faces.astype(np.uint32))
        )
        hit = scene.cast_rays(self._rays, nthreads=0)
        face = hit["primitive_ids"].numpy().astype(np.int64)
        face[face == scene.INVALID_ID] = -1
        uv = hit["primitive_uvs"].numpy()
        bary = np.stack([1 - uv[..., 0] - uv[..., 1], uv[..., 0], uv[..., 1]], axis=-1)
        # Ray directions have z = 1, so the hit distance along them is the depth.
        depth = hit["t_hit"].numpy()
        return Raster(face, bary, depth)


def sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup. texture (T, T, 3) uint8; uv (H, W, 2) glTF convention -> (H, W, 3) float."""
    size = np.array([texture.shape[1], texture.shape[0]], dtype=np.float32)
    px = uv.astype(np.float32) * size - 0.5
    return cv2.remap(texture, px[..., 0], px[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE).astype(np.float32)


LIGHT_DIR = np.array([-0.3, -0.5, -0.8])  # from the scene towards the light, camera space
SPECULAR_EXPONENT = 24.0  # Blinn-Phong
SPECULAR_PEAK = 0.12 * 255  # grey levels a highlight adds at its centre


def shade(
    raster: Raster,
    vertices: np.ndarray,
    faces: np.ndarray,
    uvs: np.ndarray,
    texture: np.ndarray,
    background: np.ndarray,
    light_dir: np.ndarray = LIGHT_DIR,
    ambient: float = 0.35,
) -> np.ndarray:
    """A textured, Lambert + Blinn-Phong shaded image over a background.

    vertices (V, 3) camera space; uvs (V, 2); texture (T, T, 3) uint8 BGR;
    background (H, W, 3) uint8 BGR -> (H, W, 3) uint8 BGR.
    light_dir points from the scene towards the light, camera space.
    """
    normals = raster.interpolate(faces, vertex_normals(vertices, faces))
    normals /= np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-9)
    albedo = sample_texture(texture, raster.interpolate(faces, uvs))
    light = light_dir / np.linalg.norm(light_dir)
    # Both sides lit alike: a hit may come from a back face at a finger's silhouette.
    ndotl = np.abs(normals @ light)
    half = light + np.array([0.0, 0.0, -1.0])
    half /= np.linalg.norm(half)
    spec = np.abs(normals @ half) ** SPECULAR_EXPONENT * SPECULAR_PEAK
    colour = albedo * (ambient + (1 - ambient) * ndotl[..., None]) + spec[..., None]
    out = background.astype(np.float32).copy()
    out[raster.mask] = colour[raster.mask]
    return np.clip(out, 0, 255).astype(np.uint8)
