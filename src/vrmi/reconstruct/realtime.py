"""The real-time path: mesh the organised depth image directly.

Neighbouring pixels already know their neighbours, so no search, no implicit
function: every 2x2 block of valid foreground pixels (on a grid of `stride`)
gives two triangles, unless the depth jumps across it more than a surface at
`max_slope_deg` to the viewing ray would (a silhouette: the triangle would
bridge the hand and what is behind it). Pure numpy, a few ms per 640x480 frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vrmi.reconstruct.geometry import Mesh
from vrmi.reconstruct.pointcloud import pixel_rays
from vrmi.reconstruct.rgbd import RGBDFrame


@dataclass(frozen=True)
class RealtimeParams:
    stride: int = 2  # pixel step of the vertex grid: 2 -> 320x240 grid at 640x480
    max_slope_deg: float = 80.0  # steeper than this to the viewing ray is a depth edge, not surface
    median_px: int = 0  # 3 or 5: median-filter depth first (noisy sensors); 0: off


def organised_mesh(frame: RGBDFrame, mask: np.ndarray, params: RealtimeParams = RealtimeParams()) -> Mesh:
    """Triangulate the masked depth image. mask: (H, W) bool. Returns a Mesh facing the camera."""
    s = max(1, int(params.stride))
    depth = frame.depth
    if params.median_px in (3, 5):
        import cv2

        depth = cv2.medianBlur(depth, params.median_px)
    z = np.where(mask, depth, 0.0)[::s, ::s]
    rx, ry = (r[::s, ::s] for r in pixel_rays(frame.intrinsics))
    valid = z > 0
    gh, gw = z.shape
    index = np.full((gh, gw), -1, dtype=np.int64)
    index[valid] = np.arange(int(valid.sum()))

    a, b = index[:-1, :-1], index[:-1, 1:]
    c, d = index[1:, :-1], index[1:, 1:]
    za, zb, zc, zd = z[:-1, :-1], z[:-1, 1:], z[1:, :-1], z[1:, 1:]
    # Depth step a surface at the slope limit makes between grid neighbours at depth z.
    f = min(frame.intrinsics.fx, frame.intrinsics.fy)
    k = math.tan(math.radians(params.max_slope_deg)) * s / f
    tris = []
    for (i0, z0), (i1, z1), (i2, z2) in (((a, za), (c, zc), (b, zb)), ((b, zb), (c, zc), (d, zd))):
        zmin = np.minimum(np.minimum(z0, z1), z2)
        zmax = np.maximum(np.maximum(z0, z1), z2)
        ok = (i0 >= 0) & (i1 >= 0) & (i2 >= 0) & (zmax - zmin <= k * zmin)
        tris.append(np.stack([i0[ok], i1[ok], i2[ok]], axis=1))
    faces = np.concatenate(tris, axis=0)

    zv = z[valid]
    verts = np.stack([rx[valid] * zv, ry[valid] * zv, zv], axis=1).astype(np.float32)
    colors = frame.color[::s, ::s][valid] if frame.color is not None else None
    # Drop vertices no triangle uses (isolated pixels) and renumber.
    used = np.zeros(len(verts), dtype=bool)
    used[faces.ravel()] = True
    remap = np.cumsum(used) - 1
    return Mesh(verts[used], remap[faces].astype(np.int32), colors[used] if colors is not None else None)
