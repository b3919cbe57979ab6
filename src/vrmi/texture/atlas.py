"""The texture atlas: which surface point every texel of the UV map stands for.

Texel (row i, column j) of a T x T map has its centre at uv = ((j + 0.5) / T,
(i + 0.5) / T) in glTF convention (v down), the same lookup as
vrmi.render.sample_texture. Rasterising the model's UV triangles once gives,
per covered texel, its face and barycentric weights; posing the mesh then
places every texel in camera space with one weighted sum, so projecting a
photo onto the map is a gather, not a render.
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass

import cv2
import numpy as np

from vrmi.hand import HandModel


@dataclass(frozen=True, eq=False)
class Atlas:
    """Covered texels of one model's UV layout at one resolution.

    N texels lie on the surface; everything else in the map is gutter.
    """

    size: int  # T: the map is T x T
    index: np.ndarray  # (N,) flat texel index i * T + j
    face: np.ndarray  # (N,) face each texel lies on
    bary: np.ndarray  # (N, 3) float32 barycentric weights of that face's corners
    palm: np.ndarray  # (N,) bool: on the palm side (rest normal points out of the palm)
    area: np.ndarray  # (N,) float64 m^2 of rest surface each texel stands for
    faces: np.ndarray  # (F, 3) the model's faces

    @property
    def mask(self) -> np.ndarray:
        """(T, T) bool: texels on the surface."""
        m = np.zeros(self.size * self.size, bool)
        m[self.index] = True
        return m.reshape(self.size, self.size)

    @functools.cached_property
    def corners_t(self) -> np.ndarray:
        """(3, N): the vertices of each texel's face, corner by corner (contiguous rows)."""
        return np.ascontiguousarray(self.faces[self.face].T.astype(np.intp))

    @functools.cached_property
    def bary_t(self) -> np.ndarray:
        """(3, N) float32: bary, corner by corner."""
        return np.ascontiguousarray(self.bary.T)

    @functools.cached_property
    def _weights(self):
        """(N, V) sparse barycentric weights: texel values are one sparse product away."""
        from scipy.sparse import csr_matrix

        n = len(self.index)
        cols = self.faces[self.face].ravel()
        rows = np.repeat(np.arange(n), 3)
        nv = int(self.faces.max()) + 1
        return csr_matrix((self.bary.ravel().astype(np.float64), (rows, cols)), shape=(n, nv))

    def points(self, vertices: np.ndarray) -> np.ndarray:
        """Per-vertex values (V, C) (positions, normals) -> (N, C) at the texels."""
        return self._weights @ np.asarray(vertices, np.float64)

    def scatter(self, values: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """Per-texel values (N, ...) -> a (T, T, ...) map, fill elsewhere."""
        out = np.full((self.size * self.size,) + values.shape[1:], fill, dtype=values.dtype)
        out[self.index] = values
        return out.reshape((self.size, self.size) + values.shape[1:])

    def gather(self, image: np.ndarray) -> np.ndarray:
        """A (T, T, ...) map -> its (N, ...) texels."""
        return image.reshape((self.size * self.size,) + image.shape[2:])[self.index]


def _rasterise(uvs: np.ndarray, faces: np.ndarray, size: int):
    """Texels covered by each UV triangle (later faces win where they overlap).

    OpenCV's polygon fill also takes texels a triangle's edge only grazes, so
    the charts have no cracks; their weights are clipped back onto the face.
    """
    px = uvs.astype(np.float64) * size - 0.5  # texel-centre coordinates
    ids = np.zeros((size, size), np.int32)
    pts = np.round(px * 16).astype(np.int32)
    for f, tri in enumerate(faces):
        cv2.fillConvexPoly(ids, pts[tri], (f + 1,), lineType=cv2.LINE_8, shift=4)
    index = np.flatnonzero(ids.ravel())
    face = ids.ravel()[index].astype(np.int64) - 1
    p = np.column_stack([index % size, index // size]).astype(np.float64)
    p0, p1, p2 = (px[faces[face, k]] for k in range(3))
    m = np.stack([p1 - p0, p2 - p0], -1)  # (N, 2, 2)
    det = m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0]
    det = np.where(np.abs(det) > 1e-12, det, 1e-12)
    d = p - p0
    s = (d[:, 0] * m[:, 1, 1] - d[:, 1] * m[:, 0, 1]) / det
    t = (m[:, 0, 0] * d[:, 1] - m[:, 1, 0] * d[:, 0]) / det
    bary = np.clip(np.column_stack([1 - s - t, s, t]), 0, None)
    bary /= np.maximum(bary.sum(1, keepdims=True), 1e-12)
    return index, face, bary.astype(np.float32)


_CACHE: dict[tuple[bytes, int], Atlas] = {}


def _atlas_of(model: HandModel, size: int) -> Atlas:
    index, face, bary = _rasterise(model.uvs, model.faces, size)
    tri = model.v_template[model.faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    # A face's area shared among its texels: coverage is a share of skin, not of texels.
    per_face = np.bincount(face, minlength=len(model.faces))
    area = 0.5 * np.linalg.norm(normal, axis=1)[face] / per_face[face]
    # The model frame's +z leaves the back of the hand (vrmi.hand.model).
    return Atlas(size, index, face, bary, normal[face, 2] < 0, area, model.faces)


def build_atlas(model: HandModel, size: int = 1024) -> Atlas:
    """The atlas of model's UV layout at size x size (cached per layout and size)."""
    if size < 64 or size > 8192:
        raise ValueError(f"texture size {size}: must be 64 to 8192 texels")
    # Keyed by content, not identity: every load_hand_model call makes a new HandModel.
    key = (hashlib.sha1(b"".join(np.ascontiguousarray(a).tobytes() for a in (
        model.uvs, model.faces, model.v_template))).digest(), int(size))
    if key not in _CACHE:
        if len(_CACHE) >= 8:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = _atlas_of(model, int(size))
    return _CACHE[key]
