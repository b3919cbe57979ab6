"""One photo onto the UV map: which texels a camera sees, their colour and how well.

Every texel of the atlas is placed on the posed mesh and projected into the
image. A texel counts as seen when it faces the camera and a ray from the
camera centre to it meets no other surface first (Open3D RaycastingScene:
one ray per candidate texel, so the cost follows the texture, not the photo's
size). Its weight says how much to trust it:

    weight = sampling * facing^1.5 * edge

sampling: image pixels per millimetre of surface there (focal / depth), so a
near view beats a far one; facing: cosine between the surface normal and
the line of sight (grazing views smear); edge: a ramp from 0 at the hand's
silhouette to 1 at `edge_px` inside, because a small pose error puts
background into the texels next to the outline.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vrmi.render.raycast import vertex_normals
from vrmi.texture.atlas import Atlas

MIN_FACING = 0.08  # cos of ~85 degrees: closer to grazing is not seen
OCCLUSION_TOL_M = 0.0015  # a surface this far in front of the texel hides it


@dataclass(frozen=True)
class ViewSample:
    """The texels one view sees. M of the atlas's N texels."""

    texels: np.ndarray  # (M,) indices into the atlas's texels
    colour: np.ndarray  # (M, 3) float32 BGR, 0-255, as the camera saw them (shaded)
    normal: np.ndarray  # (M, 3) float32 unit surface normals, camera space
    weight: np.ndarray  # (M,) float32 > 0, see the module docstring
    pixels: np.ndarray  # (M, 2) float32 where each texel lands in the image, pixels


def silhouette(vertices: np.ndarray, faces: np.ndarray, K: np.ndarray, width: int,
               height: int) -> np.ndarray:
    """(H, W) uint8 mask (255 on the hand) of the posed mesh, by filling its projected triangles."""
    z = np.maximum(vertices[:, 2:3], 1e-6)
    px = vertices[:, :2] / z * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
    pts = np.round((px - 0.5) * 16).astype(np.int32)  # pixel centres sit at integer + 0.5
    mask = np.zeros((height, width), np.uint8)
    front = vertices[faces, 2].min(1) > 1e-3
    for tri in faces[front]:
        cv2.fillConvexPoly(mask, pts[tri], 255, lineType=cv2.LINE_8, shift=4)
    return mask


def _raycast_visible(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(M, 3) points on the mesh -> (M,) bool: nothing lies between them and the camera centre."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)),
                        o3d.core.Tensor(faces.astype(np.uint32)))
    rays = np.concatenate([np.zeros_like(points), points], 1).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays), nthreads=0)["t_hit"].numpy()
    # The direction is the point itself, so the point is at t = 1.
    dist = np.linalg.norm(points, axis=1)
    return t >= 1 - OCCLUSION_TOL_M / np.maximum(dist, 1e-6)


def _remap(image: np.ndarray, px: np.ndarray) -> np.ndarray:
    """Bilinear samples (M, C) float32 of image at pixel positions px (M, 2) (centres at +0.5)."""
    m = len(px)
    cols = 1024
    rows = -(-m // cols)
    grid = np.zeros((rows * cols, 2), np.float32)
    grid[:m] = px - 0.5
    out = cv2.remap(image, grid[:, 0].reshape(rows, cols), grid[:, 1].reshape(rows, cols),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(rows * cols, -1)[:m].astype(np.float32)


def extract_view(atlas: Atlas, vertices: np.ndarray, K: np.ndarray, image: np.ndarray,
                 edge_px: float = 6.0, mask: np.ndarray | None = None) -> ViewSample:
    """The texels image sees of the hand posed as vertices.

    vertices: (V, 3) camera space, metres (HandModel.pose); K: (3, 3);
    image: (H, W, 3) uint8 BGR. mask: the hand's silhouette in the image
    (H, W) uint8, else that of the posed mesh.
    """
    h, w = image.shape[:2]
    faces = atlas.faces
    p = atlas.points(vertices).astype(np.float32)
    n = atlas.points(vertex_normals(vertices, faces)).astype(np.float32)
    z = p[:, 2]
    ok = z > 1e-3
    fx, fy, cx, cy = (np.float32(v) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    inv_z = 1 / np.where(ok, z, 1)
    px = np.column_stack([p[:, 0] * inv_z * fx + cx, p[:, 1] * inv_z * fy + cy])
    ok &= (px[:, 0] >= 0.5) & (px[:, 0] <= w - 0.5) & (px[:, 1] >= 0.5) & (px[:, 1] <= h - 0.5)
    idx = np.flatnonzero(ok)
    pi, ni = p[idx], n[idx]
    facing = -np.einsum("nc,nc->n", ni, pi) / np.sqrt(
        np.einsum("nc,nc->n", ni, ni) * np.einsum("nc,nc->n", pi, pi) + 1e-20)
    front = facing > MIN_FACING
    idx, facing = idx[front], facing[front]
    seen = _raycast_visible(vertices, faces, p[idx])
    idx, facing = idx[seen], facing[seen]
    if mask is None:
        mask = silhouette(vertices, faces, K, w, h)
    edge = cv2.distanceTransform((mask > 0).astype(np.uint8), cv2.DIST_L2, 3)
    pxi = px[idx]
    e = _remap(edge, pxi)[:, 0]
    weight = (fx / z[idx] / 1000) * facing ** 1.5 * np.clip(e / edge_px, 0, 1)
    keep = weight > 1e-4
    idx = idx[keep]
    normal = n[idx]
    normal /= np.sqrt(np.einsum("nc,nc->n", normal, normal) + 1e-20)[:, None]
    return ViewSample(idx, _remap(image, pxi[keep]), normal, weight[keep].astype(np.float32),
                      pxi[keep])
