"""Where the posed mesh lies in the image: its pixel box, depth map and silhouette.

The projected triangles are rasterised at pixel centres, row by row (each face's span of
columns on each row it crosses): the pixels an Open3D ray cast through each pixel centre
would hit, at a third of its cost on the hand's ~3,000 faces (no BVH to build per pose).
"""

from __future__ import annotations

import numpy as np

from vrmi.hand.lbs import project

NEAR_M = 1e-3  # faces with a corner nearer the camera plane than this are not drawn


def pixel_box(vertices: np.ndarray, K: np.ndarray, width: int, height: int,
              pad: int = 2) -> tuple[int, int, int, int]:
    """Pixel box (x0, y0, x1, y1) around the projected mesh, pad pixels wider, inside the image."""
    front = vertices[vertices[:, 2] > NEAR_M]
    if len(front) == 0:
        return 0, 0, 0, 0
    px = project(front, K)
    x0, y0 = np.clip(np.floor(px.min(0)).astype(int) - pad, 0, [width, height])
    x1, y1 = np.clip(np.ceil(px.max(0)).astype(int) + pad, 0, [width, height])
    return int(x0), int(y0), int(x1), int(y1)


def face_spans(px: np.ndarray, faces: np.ndarray, height: int, width: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The pixel centres inside each projected face, row by row: (row, first column, last
    column, face), int64 arrays of one entry per (face, row) with first <= last, all inside a
    height x width image. px: (V, 2) projected vertices; faces: (F, 3); pixel (i, j)'s centre
    is at (i + 0.5, j + 0.5)."""
    c = (px - 0.5)[faces]  # (F, 3, 2): the centres at integers
    y_lo = np.maximum(np.ceil(c[:, :, 1].min(1)), 0).astype(np.int64)
    y_hi = np.minimum(np.floor(c[:, :, 1].max(1)), height - 1).astype(np.int64)
    rows = np.maximum(y_hi - y_lo + 1, 0)
    face = np.repeat(np.arange(len(faces)), rows)
    y = (y_lo[face] + np.arange(len(face)) - np.repeat(np.cumsum(rows) - rows, rows)).astype(float)
    x_lo, x_hi = np.full(len(face), np.inf), np.full(len(face), -np.inf)
    t = c[face]
    # A row meets the face on two of its edges (three at a corner): the span lies between.
    for a, b in ((0, 1), (1, 2), (2, 0)):
        pa, pb = t[:, a], t[:, b]
        dy = pb[:, 1] - pa[:, 1]
        on = (np.minimum(pa[:, 1], pb[:, 1]) <= y) & (y <= np.maximum(pa[:, 1], pb[:, 1])) & (dy != 0)
        x = pa[:, 0] + (y - pa[:, 1]) / np.where(on, dy, 1) * (pb[:, 0] - pa[:, 0])
        x_lo = np.where(on, np.minimum(x_lo, x), x_lo)
        x_hi = np.where(on, np.maximum(x_hi, x), x_hi)
    first, last = np.maximum(np.ceil(x_lo), 0), np.minimum(np.floor(x_hi), width - 1)
    keep = first <= last
    return (y[keep].astype(np.int64), first[keep].astype(np.int64), last[keep].astype(np.int64),
            face[keep])


def _in_front(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The faces whose corners all lie in front of the camera: (F', 3)."""
    return faces[(vertices[faces, 2] > NEAR_M).all(1)]


def depth_map(vertices: np.ndarray, faces: np.ndarray, K: np.ndarray, width: int,
              height: int) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """Depth of the posed mesh at each pixel centre of its box: ((h, w) float32 z, inf off the
    mesh; the box x0, y0, x1, y1).

    Per pixel of the hand's box, not per texel: at 1024^2 the seen texels outnumber the hand's
    pixels about 8 to 1.
    """
    x0, y0, x1, y1 = box = pixel_box(vertices, K, width, height)
    if x1 <= x0 or y1 <= y0:  # the mesh is not in the image
        return np.full((max(y1 - y0, 1), max(x1 - x0, 1)), np.inf, np.float32), (
            x0, y0, max(x1, x0 + 1), max(y1, y0 + 1))
    h, w = y1 - y0, x1 - x0
    faces = _in_front(vertices, faces)
    px = project(vertices, K) - [x0 + 0.5, y0 + 0.5]  # pixel (i, j)'s centre at (i, j)
    # 1/z is affine in the image over a face: its plane through the corners, per face.
    corners = np.concatenate([px[faces], np.ones(faces.shape + (1,))], axis=2)  # (F, 3, 3)
    flat = np.abs(np.linalg.det(corners)) < 1e-9
    corners[flat] = np.eye(3)  # a face seen edge-on covers no pixel centre (face_spans)
    plane = np.linalg.solve(corners, 1 / vertices[faces, 2][..., None])[..., 0]  # (F, 3)
    y, first, last, face = face_spans(px + 0.5, faces, h, w)
    n = last - first + 1
    row = np.repeat(y, n)
    col = np.repeat(first, n) + np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
    f = np.repeat(face, n)
    z = 1 / (plane[f, 0] * col + plane[f, 1] * row + plane[f, 2])
    depth = np.full(h * w, np.inf, np.float32)
    np.minimum.at(depth, row * w + col, z.astype(np.float32))
    return depth.reshape(h, w), box


def silhouette(vertices: np.ndarray, faces: np.ndarray, K: np.ndarray, width: int,
               height: int) -> np.ndarray:
    """(H, W) uint8 mask (255 on the hand) of the posed mesh: the pixels whose centre it covers."""
    mask = np.zeros((height, width), np.uint8)
    x0, y0, x1, y1 = pixel_box(vertices, K, width, height)
    if x1 <= x0 or y1 <= y0:
        return mask
    h, w = y1 - y0, x1 - x0
    y, first, last, _ = face_spans(project(vertices, K) - [x0, y0], _in_front(vertices, faces), h, w)
    # Each span +1 at its first column and -1 past its last: a running sum along the row is
    # above zero on the union of the spans.
    size = h * (w + 1)
    ends = (np.bincount(y * (w + 1) + first, minlength=size)
            - np.bincount(y * (w + 1) + last + 1, minlength=size))
    mask[y0:y1, x0:x1] = (np.cumsum(ends.reshape(h, w + 1), axis=1)[:, :w] > 0) * np.uint8(255)
    return mask
