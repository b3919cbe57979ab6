"""One photo onto the UV map: which texels a camera sees, their colour and how well.

Every texel of the atlas is placed on the posed mesh and projected into the
image. A texel counts as seen when it faces the camera and nothing lies in
front of it: the mesh's depth at each pixel centre of the hand's box
(render/depth.py, the faces rasterised) gives a depth map, the hand's
silhouette with it, and a texel is hidden when the surface along its pixel's
ray is nearer than its own tangent plane there. Only texels on faces that
turn towards the camera are looked at.
Its weight says how much to trust it:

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

from vrmi.render.depth import depth_map
from vrmi.render.raycast import vertex_normals
from vrmi.texture.atlas import Atlas

MIN_FACING = 0.08  # cos of ~85 degrees: closer to grazing is not seen
OCCLUSION_TOL_M = 0.0015  # a surface this far in front of the texel hides it
FACING_POWER = 1.5


@dataclass(frozen=True)
class ViewSample:
    """The texels one view sees. M of the atlas's N texels."""

    texels: np.ndarray  # (M,) indices into the atlas's texels
    colour: np.ndarray  # (M, 3) float32 BGR, 0-255, as the camera saw them (shaded)
    normal: np.ndarray  # (M, 3) float32 unit surface normals, camera space
    weight: np.ndarray  # (M,) float32 > 0, see the module docstring
    pixels: np.ndarray  # (M, 2) float32 where each texel lands in the image, pixels


def _remap(image: np.ndarray, px: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """Samples (M, C) float32 of image at pixel positions px (M, 2) (centres at +0.5), bilinear
    unless interpolation says otherwise."""
    m = len(px)
    if m == 0:  # cv2.remap refuses an empty map
        return np.zeros((0, image.shape[2] if image.ndim == 3 else 1), np.float32)
    cols = 1024
    rows = -(-m // cols)
    grid = np.zeros((rows * cols, 2), np.float32)
    grid[:m] = px - 0.5
    out = cv2.remap(image, grid[:, 0].reshape(rows, cols), grid[:, 1].reshape(rows, cols),
                    interpolation, borderMode=cv2.BORDER_REPLICATE)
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
    vn = vertex_normals(vertices, faces)
    # Faces none of whose corners face the camera hold no seen texel: skip their texels early.
    # (A texel's normal is a blend of its corners': with all of them below MIN_FACING - 0.05
    # it reaches MIN_FACING only if they differ by more than ~135 degrees.)
    v_facing = -np.einsum("vc,vc->v", vn, vertices) / np.maximum(
        np.linalg.norm(vertices, axis=1), 1e-9)
    face_ok = v_facing[faces].max(1) > MIN_FACING - 0.05
    cand = np.flatnonzero(face_ok[atlas.face])
    # Coordinate by coordinate ((3, M) rows): gathers of scalars, far faster than of 3-vectors.
    c = np.take(atlas.corners_t, cand, axis=1)
    b = np.take(atlas.bary_t, cand, axis=1)
    vt = np.ascontiguousarray(vertices.T, np.float32)
    nt = np.ascontiguousarray(vn.T, np.float32)
    p = sum(np.take(vt, c[k], axis=1) * b[k] for k in range(3))
    n = sum(np.take(nt, c[k], axis=1) * b[k] for k in range(3))
    n /= np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2] + 1e-20)
    z = p[2]
    fx, fy, cx, cy = (np.float32(v) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    inv_z = 1 / np.where(z > 1e-3, z, 1)
    px, py = p[0] * inv_z * fx + cx, p[1] * inv_z * fy + cy
    n_dot_p = n[0] * p[0] + n[1] * p[1] + n[2] * p[2]
    facing = -n_dot_p * np.sqrt(inv_z * inv_z / (1 + (p[0] * inv_z) ** 2 + (p[1] * inv_z) ** 2))
    keep = np.flatnonzero((z > 1e-3) & (px >= 0.5) & (px <= w - 0.5) & (py >= 0.5)
                          & (py <= h - 0.5) & (facing > MIN_FACING))
    n = np.take(n, keep, axis=1)
    px, py, z, facing, n_dot_p, cand = (
        np.take(a, keep) for a in (px, py, z, facing, n_dot_p, cand))

    depth, (x0, y0, x1, y1) = depth_map(vertices, faces, K, w, h)
    ix = np.clip(px.astype(np.int32) - x0, 0, x1 - x0 - 1)
    iy = np.clip(py.astype(np.int32) - y0, 0, y1 - y0 - 1)
    # The texel's tangent plane met by the ray of the pixel it falls in: where the first hit
    # along that ray would be if the texel were in front, exact up to the surface's curvature.
    n_dot_d = (n[0] * ((ix + x0 + 0.5 - cx) / fx) + n[1] * ((iy + y0 + 0.5 - cy) / fy) + n[2])
    z_plane = n_dot_p / np.minimum(n_dot_d, -1e-6)
    seen = np.flatnonzero(depth[iy, ix] >= z_plane - OCCLUSION_TOL_M)
    if mask is None:
        mask = np.zeros((h, w), np.uint8)
        mask[y0:y1, x0:x1] = np.isfinite(depth)
    edge = cv2.distanceTransform((mask > 0).astype(np.uint8), cv2.DIST_L2, 3)
    pix = np.column_stack([px[seen], py[seen]])
    e = _remap(edge, pix)[:, 0]
    weight = (fx / z[seen] / 1000) * facing[seen] ** FACING_POWER * np.clip(e / edge_px, 0, 1)
    good = weight > 1e-4
    sel = seen[good]
    # Colour bicubic: a hand pixel spans ~3 texels, so most texels fall between pixel centres,
    # where bilinear blends flatten freckles and lines the most (measured on the sample: spots'
    # contrast kept 0.88 -> 0.97, +0.16 dB with true poses). The edge ramp stays bilinear:
    # bicubic overshoot there moves weight onto the outline (-0.6 dB with unrefined poses).
    colour = _remap(image, pix[good], cv2.INTER_CUBIC)
    return ViewSample(cand[sel], colour, np.take(n, sel, axis=1).T.copy(),
                      weight[good].astype(np.float32), pix[good])
