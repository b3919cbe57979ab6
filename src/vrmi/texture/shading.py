"""Taking the lighting out of the views (and putting it back for re-rendering).

A camera sees albedo x shading. Under distant light fixed relative to the
camera, the shading of a diffuse surface is a smooth function of the
camera-space normal, which low-order spherical harmonics capture well
(Ramamoorthi & Hanrahan 2001). Skin albedo varies little over a hand
compared with shading, so a robust least-squares fit, colour ~ SH(normal)
@ c per colour channel, recovers the shading up to the albedo's mean;
freckles, creases and highlights are outliers the robust weights drop.

Lighting accumulates the fit over all the views of a session (the light
stays with the camera: a room lamp and a phone, a webcam), so every view is
delit by the same function and the views agree. Dividing by it gives the
albedo in units of "the brightest light of the session": the fit's maximum
over the normals that face the camera counts as 1. The overall level of an
albedo is unknowable without a colour reference (a brighter lamp and darker
skin look the same); this convention keeps one session's views consistent.
"""

from __future__ import annotations

import numpy as np

ORDER = 2


def sh_basis(normals: np.ndarray, order: int = ORDER) -> np.ndarray:
    """(M, 3) unit normals -> (M, 9) real SH basis of orders 0-2 (unnormalised); 16 for order 3."""
    return _basis_rows(normals, order).T


def _basis_rows(normals: np.ndarray, order: int = ORDER) -> np.ndarray:
    """sh_basis as (K, M) rows, written in place: each term is one pass over contiguous memory."""
    x, y, z = (np.ascontiguousarray(normals[:, k]) for k in range(3))
    out = np.empty((9 if order == 2 else 16, len(x)), x.dtype)
    out[0], out[1], out[2], out[3] = 1, x, y, z
    np.multiply(x, y, out=out[4])
    np.multiply(x, z, out=out[5])
    np.multiply(y, z, out=out[6])
    xx, yy, zz = x * x, y * y, z * z
    np.subtract(xx, yy, out=out[7])
    np.multiply(zz, 3, out=out[8])
    out[8] -= 1
    if order >= 3:
        out[9:] = [y * (3 * xx - yy), x * y * z, y * (5 * zz - 1), z * (5 * zz - 3),
                   x * (5 * zz - 1), z * (xx - yy), x * (xx - 3 * yy)]
    return out


def _front_normals(count: int = 2000) -> np.ndarray:
    """Unit normals spread over the hemisphere facing the camera (z < 0), Fibonacci lattice."""
    i = np.arange(count) + 0.5
    z = -i / count
    r = np.sqrt(1 - z * z)
    phi = i * np.pi * (3 - np.sqrt(5))
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def _robust_weights(b: np.ndarray, y: np.ndarray, base: np.ndarray, iterations: int) -> np.ndarray:
    """IRLS with Cauchy weights; returns the final (M, 3) weights."""
    w = np.repeat(base[:, None], 3, 1)
    k = b.shape[1]
    for _ in range(iterations):
        # The three channels' normal equations solved as one batch.
        a = np.stack([(b * w[:, c:c + 1]).T @ b for c in range(3)]) + 1e-6 * np.eye(k)
        coef = np.linalg.solve(a, (b.T @ (w * y)).T[..., None])[..., 0].T
        r = y - b @ coef
        # A freckle or a highlight is an outlier, not lighting.
        sigma = 1.4826 * np.median(np.abs(r), axis=0) + 1e-6
        w = base[:, None] / (1 + (r / (2 * sigma)) ** 2)
    return w


class Lighting:
    """One session's shading, fitted over every view added so far."""

    def __init__(self, order: int = ORDER):
        self.order = order
        k = 9 if order == 2 else 16
        self._bwb = np.zeros((3, k, k))
        self._bwy = np.zeros((k, 3))
        self._coef: np.ndarray | None = None

    def add(self, colour: np.ndarray, normals: np.ndarray, weights: np.ndarray | None = None,
            max_samples: int = 12000, iterations: int = 3) -> None:
        """One view's observed colour (M, 3) 0-255 at unit normals (M, 3), camera space."""
        step = max(1, len(colour) // max_samples)  # nine coefficients need no 10^5 samples
        b = sh_basis(normals[::step].astype(np.float64), self.order)
        y = colour[::step].astype(np.float64)
        base = np.ones(len(b)) if weights is None else np.asarray(weights[::step], np.float64)
        w = _robust_weights(b, y, base, iterations)
        for c in range(3):
            bw = b * w[:, c:c + 1]
            self._bwb[c] += bw.T @ b
            self._bwy[:, c] += bw.T @ y[:, c]
        self._coef = None

    @property
    def coef(self) -> np.ndarray:
        """(K, 3) SH coefficients, scaled so the brightest camera-facing normal has shading 1."""
        if self._coef is None:
            k = self._bwy.shape[0]
            coef = np.stack([np.linalg.solve(self._bwb[c] + 1e-6 * np.eye(k), self._bwy[:, c])
                             for c in range(3)], 1)
            peak = (sh_basis(_front_normals(), self.order) @ coef).max(0)
            self._coef = coef / np.maximum(peak, 1e-6)
        return self._coef

    def shading(self, normals: np.ndarray) -> np.ndarray:
        """(M, 3) unit normals -> (M, 3) shading factors in (0, 1]."""
        return shading(self.coef, normals, self.order)


def shading(coef: np.ndarray, normals: np.ndarray, order: int = ORDER) -> np.ndarray:
    """(K, 3) coefficients, (M, 3) normals -> (M, 3) shading factors, floored at 0.05.

    float32 normals give float32 shading (the texture path: 10^6 texels), others float64.
    """
    dtype = np.float32 if normals.dtype == np.float32 else np.float64
    rows = _basis_rows(normals.astype(dtype, copy=False), order)
    return np.maximum(coef.T.astype(dtype) @ rows, dtype(0.05)).T


def delight(colour: np.ndarray, normals: np.ndarray, weights: np.ndarray | None = None,
            order: int = ORDER) -> tuple[np.ndarray, np.ndarray]:
    """One view on its own: observed (M, 3) -> (albedo (M, 3) float32 0-255, SH coefficients)."""
    light = Lighting(order)
    light.add(colour, normals, weights)
    return (colour / light.shading(normals)).astype(np.float32), light.coef
