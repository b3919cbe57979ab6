"""Taking the lighting out of the views (and putting it back for re-rendering).

A camera sees, per colour channel, albedo x diffuse shading + a highlight
(the dichromatic model: light reflected at the skin's surface keeps the
light's colour, so the highlight is the same in all three channels). Under
distant light fixed relative to the camera both are functions of the
camera-space normal:

- the diffuse shading is smooth, and low-order spherical harmonics capture it
  well (Ramamoorthi & Hanrahan 2001), one set of coefficients per channel;
- the highlight is a Blinn-Phong lobe, ks * max(0, n . h)^p, around the half
  vector h between the light and the camera: five numbers.

Skin albedo varies little over a hand compared with shading, so a robust
least-squares fit of colour ~ SH(normal) @ c + ks * lobe(normal) recovers
both up to the albedo's mean; freckles and creases are outliers the robust
weights drop. The lobe's direction and exponent are found by search (for each
candidate the SH coefficients and ks are linear); a lobe is kept only when it
is significant against the noise, white in all three channels and within 50
degrees of the camera axis (see fit_light). Without the lobe the highlight would be absorbed into
the SH fit, whose division then leaves the highlight's white in the albedo
(measured on the synthetic sample: 1.2 dB of texture PSNR).

Lighting fits over all the views of a session (the light stays with the
camera: a room lamp and a phone, a webcam), from a bounded uniform sample of
their texels (chosen by a hash of each texel and view, see Lighting), so every
view is delit by the same function and the views agree.
Albedo = (colour - highlight) / shading, in units of "the brightest light of
the session": the diffuse fit's maximum over the normals that face the camera
counts as 1. The overall level of an albedo is unknowable without a colour
reference (a brighter lamp and darker skin look the same); this convention
keeps one session's views consistent.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

ORDER = 2
SPECULAR_EXPONENTS = (8, 16, 32, 64)  # the coarse search's lobe widths (half width 24-8 degrees)
MIN_EXPONENT = 8.0  # broader is not a highlight: smooth shading the SH fit must take
# A lobe must lower the weighted residual by this many times the noise variance per sample:
# chance alone, over the ~600 candidates searched, gives about 15.
SPECULAR_SIGNIFICANCE = 40.0
MIN_FIT_SAMPLES = 200  # fewer and no lobe is searched (9 + 5 numbers need many more)
# The half vector lies halfway between the camera axis and the light: a lamp in front of the
# hand puts it within 45 degrees of the axis. Lobes farther out are what grazing normals at the
# outline get wrong (background, a sleeve, the rim), not a highlight.
MAX_HIGHLIGHT_DEG = 50.0
# Each channel's own fit of the lobe found must give at least this share of the largest: a
# lamp's highlight on skin is white (0.92 on the sample), while light that is bluer on one side
# of the hand than the other also shows in the search's colour direction (0.5 or less on the
# real test video).
MIN_WHITENESS = 0.7
MAX_EXPONENT = 128.0
# Texels the fit keeps (uniform over every view added). Which ones is a draw, and the texture
# depends on it: over 5 seeds the sample's estimated-pose PSNR spans 0.75 dB with 8000, 0.36
# with 32000 and 0.23 with 64000 (bench/texture_steady.py), the fit taking 0.09, 0.5, 1.1 s.
SAMPLES = 32000
SAMPLES_PER_VIEW = 8000  # a view offers about this many; one alone (a photo) is fitted as well
LUT_SIZE = 256  # the evaluation table's side (1.4 degrees of normal per cell)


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


def _highlight_directions(count: int = 150) -> np.ndarray:
    """About count unit vectors, evenly spread within MAX_HIGHLIGHT_DEG of the camera axis (-z)."""
    cap = 1 - np.cos(np.radians(MAX_HIGHLIGHT_DEG))  # the cone's share of the hemisphere
    d = _front_normals(int(np.ceil(count / cap)))
    return d[_in_cone(d)]


def _in_cone(d: np.ndarray) -> np.ndarray:
    return -d[:, 2] >= np.cos(np.radians(MAX_HIGHLIGHT_DEG))


def _around(h: np.ndarray, step_rad: float) -> np.ndarray:
    """h and those of 24 directions on a 5 x 5 grid of tangent offsets of step_rad around it
    that lie within MAX_HIGHLIGHT_DEG of the camera axis."""
    a = np.cross(h, [1.0, 0, 0] if abs(h[0]) < 0.9 else [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(h, a)
    g = np.arange(-2, 3) * step_rad
    d = h + g[:, None, None] * a + g[None, :, None] * b
    d = d.reshape(-1, 3)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d[_in_cone(d) | (np.arange(len(d)) == 12)]  # 12: h itself


def _solve(b: np.ndarray, y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted least squares per channel: b (M, K), y (M, 3), w (M, 3) -> (K, 3)."""
    k = b.shape[1]
    a = np.stack([(b * w[:, c:c + 1]).T @ b for c in range(3)]) + 1e-6 * np.eye(k)
    return np.linalg.solve(a, (b.T @ (w * y)).T[..., None])[..., 0].T


def _robust_weights(b: np.ndarray, y: np.ndarray, base: np.ndarray, iterations: int) -> np.ndarray:
    """IRLS with Cauchy weights; returns the final (M, 3) weights."""
    w = np.repeat(base[:, None], 3, 1)
    for _ in range(iterations):
        r = y - b @ _solve(b, y, w)
        # A freckle or a highlight's rim is an outlier, not lighting.
        sigma = 1.4826 * np.median(np.abs(r), axis=0) + 1e-6
        w = base[:, None] / (1 + (r / (2 * sigma)) ** 2)
    return w


def _best_lobe(b, y, w, normals, directions, exponents):
    """The lobe (h, p, k, gain) that lowers the weighted residual of y (M,) off the SH
    basis b (M, K) most, k its height in y's units; and that residual without it.

    For a lobe column l the best k is linear: with P the weighted (W) projection off the
    basis, k = <l, W P y> / <P l, W P l>, lowering the residual by k times the numerator;
    <P l, W P l> = <l, W l> - g' (B'W B)^-1 g with g = B'W l. So each candidate costs
    matrix-vector products, no projection of its own.
    """
    inv = np.linalg.inv((b * w[:, None]).T @ b + 1e-6 * np.eye(b.shape[1]))
    py = y - b @ (inv @ (b.T @ (w * y)))
    wpy = (w * py).astype(np.float32)
    bw = (b * w[:, None]).T.astype(np.float32)
    w32 = w.astype(np.float32)
    cos = np.clip(normals.astype(np.float32) @ directions.T.astype(np.float32), 0, 1)
    best = (0.0, None, 0.0, 0.0)
    lobes, last = cos, 1.0
    for p in sorted(exponents):
        # Doubling exponents (the coarse search's) by squaring: several times faster than pow.
        lobes = lobes * lobes if p == 2 * last else cos ** np.float32(p)
        last = p
        g = (bw @ lobes).astype(np.float64)  # (K, D)
        num = (wpy @ lobes).astype(np.float64)
        den = (w32 @ (lobes * lobes)).astype(np.float64) - np.einsum("kd,kl,ld->d", g, inv, g)
        k = np.maximum(num / np.maximum(den, 1e-9), 0)  # a highlight adds light
        j = int(np.argmax(k * num))
        if k[j] * num[j] > best[0]:
            best = (float(k[j] * num[j]), directions[j], float(p), float(k[j]))
    gain, h, p, k = best
    return h, p, k, gain, float((w * py * py).sum())


@dataclass(frozen=True, eq=False)
class LightModel:
    """Fitted light: coef (K, 3) diffuse SH per channel, scaled so the brightest
    camera-facing normal has shading 1; highlight ks * max(0, n . h)^p grey levels
    (ks 0: none found).

    Evaluated through a table over the normal's octahedral map (LUT_SIZE^2, bilinear):
    a texture asks for some 6 x 10^6 slot normals, and the table is 8 times faster than the
    basis for each (its error: under 0.4 % of the shading, 0.2 grey levels of highlight).
    """

    coef: np.ndarray
    h: np.ndarray
    p: float
    ks: float
    order: int = ORDER

    def exact(self, normals: np.ndarray) -> np.ndarray:
        """(M, 3) unit normals -> (M, 4): diffuse shading per channel (floored at 0.05), then
        the highlight in grey levels."""
        n = normals.astype(np.float64)
        out = np.empty((len(n), 4))
        out[:, :3] = np.maximum(sh_basis(n, self.order) @ self.coef, 0.05)
        out[:, 3] = self.ks * np.clip(n @ self.h, 0, 1) ** self.p if self.ks > 0 else 0
        return out

    @cached_property
    def _table(self) -> np.ndarray:
        g = (np.arange(LUT_SIZE) + 0.5) / LUT_SIZE * 2 - 1
        u, v = np.meshgrid(g, g)
        return self.exact(_from_octahedral(u.ravel(), v.ravel())).reshape(
            LUT_SIZE, LUT_SIZE, 4).astype(np.float32)

    def _lookup(self, normals: np.ndarray) -> np.ndarray:
        """(M, 3) unit normals -> (M, 4) float32, as exact() by the table."""
        m = len(normals)
        u, v = _to_octahedral(np.asarray(normals, np.float32))
        rows = max(1, -(-m // 4096))  # cv2.remap wants a 2-D map of at most 32767 per side
        grid = np.zeros((2, rows * 4096), np.float32)
        half = np.float32(LUT_SIZE / 2)
        for k, c in enumerate((u, v)):  # table pixel = (c + 1) * size / 2 - 1/2
            np.multiply(c, half, out=grid[k, :m])
            grid[k, :m] += half - np.float32(0.5)
        out = cv2.remap(self._table, grid[0].reshape(rows, 4096), grid[1].reshape(rows, 4096),
                        cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out.reshape(-1, 4)[:m]

    def shading(self, normals: np.ndarray) -> np.ndarray:
        """(M, 3) unit normals -> (M, 3) float32 diffuse shading factors in (0, 1]."""
        return self._lookup(normals)[:, :3]

    def highlight(self, normals: np.ndarray) -> np.ndarray:
        """(M, 3) unit normals -> (M, 1) float32 grey levels the highlight adds (all channels)."""
        return self._lookup(normals)[:, 3:]

    def albedo(self, colour: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Observed (M, 3) 0-255 at unit normals (M, 3) -> albedo (M, 3) float32."""
        t = self._lookup(normals)
        return np.maximum(np.asarray(colour, np.float32) - t[:, 3:], 0) / t[:, :3]

    def colour(self, albedo: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Albedo (M, 3) at unit normals (M, 3) -> what the camera sees, 0-255 float32 (unclipped)."""
        t = self._lookup(normals)
        return np.asarray(albedo, np.float32) * t[:, :3] + t[:, 3:]


def _to_octahedral(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) unit normals -> u, v in [-1, 1]; the hemisphere facing the camera (z < 0) fills
    the inner square |u| + |v| <= 1, so the map's fold lies where normals face away."""
    x, y, z = (np.ascontiguousarray(n[:, k]) for k in range(3))
    s = np.abs(x) + np.abs(y)
    s += np.abs(z)
    s += 1e-20
    u, v = x / s, y / s
    back = np.flatnonzero(z > 0)  # few: the texels seen face the camera
    bu, bv = u[back], v[back]
    u[back] = (1 - np.abs(bv)) * np.where(bu >= 0, 1, -1)
    v[back] = (1 - np.abs(bu)) * np.where(bv >= 0, 1, -1)
    return u, v


def _from_octahedral(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The inverse of _to_octahedral: u, v (M,) -> (M, 3) unit normals."""
    z = -(1 - np.abs(u) - np.abs(v))
    back = z > 0
    x = np.where(back, (1 - np.abs(v)) * np.where(u >= 0, 1, -1), u)
    y = np.where(back, (1 - np.abs(u)) * np.where(v >= 0, 1, -1), v)
    n = np.column_stack([x, y, z])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def fit_light(colour: np.ndarray, normals: np.ndarray, weights: np.ndarray | None = None,
              order: int = ORDER, iterations: int = 3) -> LightModel:
    """colour (M, 3) 0-255 as seen at unit normals (M, 3), camera space -> LightModel.

    The lobe is searched in the one colour direction the skin's own colour has no part in:
    white minus its component along the skin's median colour. What the diffuse model gets
    wrong (a shadow's edge it cannot bend to, a freckle) is skin-coloured and vanishes
    there; a highlight, white, does not.
    """
    b = sh_basis(normals.astype(np.float64), order)
    n = normals.astype(np.float64)
    y = colour.astype(np.float64)
    base = np.ones(len(b)) if weights is None else np.asarray(weights, np.float64)
    w = _robust_weights(b, y, base, iterations)
    skin = np.median(y, axis=0)
    skin /= max(np.linalg.norm(skin), 1e-9)
    white = np.ones(3) - skin.sum() * skin
    reach = float(np.linalg.norm(white))  # what one grey level of highlight shows there
    ks = 0.0
    if reach > 0.05 and len(y) >= MIN_FIT_SAMPLES:
        axis = white / reach
        ye, we = y @ axis, w.mean(1)
        h, p, k, gain, resid = _best_lobe(b, ye, we, n, _highlight_directions(), SPECULAR_EXPONENTS)
        noise = resid / max(float(we.sum()), 1e-9)  # weighted residual variance per sample
        if h is not None and gain >= SPECULAR_SIGNIFICANCE * noise and k / reach >= 1.0:
            for step in (0.08, 0.03):  # 4.6 and 1.7 degrees: the coarse grid is ~7 degrees apart
                exps = sorted({float(np.clip(round(p * f, 1), MIN_EXPONENT, MAX_EXPONENT))
                               for f in (0.7, 0.85, 1, 1.2, 1.4)})
                h, p, k, _, _ = _best_lobe(b, ye, we, n, _around(h, step), exps)
            # White, or not a highlight: each channel alone (beside its own SH fit) must want
            # about the same height of the lobe.
            per = _solve(np.column_stack([b, np.clip(n @ h, 0, 1) ** p]), y, w)[-1]
            if per.min() > 0 and per.min() >= MIN_WHITENESS * per.max():
                ks = k / reach
    if ks == 0:
        h, p = np.array([0.0, 0, -1]), 1.0
    else:
        y = y - ks * (np.clip(n @ h, 0, 1) ** p)[:, None]
        w = _robust_weights(b, y, base, 2)
    coef = _solve(b, y, w)
    peak = (sh_basis(_front_normals(), order) @ coef).max(0)
    return LightModel(coef / np.maximum(peak, 1e-6), np.asarray(h, np.float64), float(p),
                      float(ks), order)


def sample_keys(texels: np.ndarray, view: int, seed: int = 0) -> np.ndarray:
    """(M,) texel indices of one view -> (M,) keys uniform in [0, 1), a hash of the texel, the
    view and the seed (splitmix64's finaliser): a texel's key is its own, whatever else the view
    saw, so one texel more or less seen moves no other texel in or out of the light's sample."""
    x = (np.asarray(texels).astype(np.uint64) | (np.uint64(view) << np.uint64(32)))
    x += np.uint64((seed + 1) * 0x9E3779B97F4A7C15 % 2 ** 64)
    x ^= x >> np.uint64(30)
    x *= np.uint64(0xBF58476D1CE4E5B9)
    x ^= x >> np.uint64(27)
    x *= np.uint64(0x94D049BB133111EB)
    x ^= x >> np.uint64(31)
    return (x >> np.uint64(11)).astype(np.float64) * 2.0 ** -53


class Lighting:
    """One session's light, fitted over every view added so far (see the module docstring):
    `refit()` brings it up to date when a texture or key-frame partial is asked for.

    The fit's sample is the `samples` (texel, view) pairs of smallest key (sample_keys), a
    view's keys stretched by its texels / SAMPLES_PER_VIEW when it saw more: so each view
    weighs as if it had offered at most SAMPLES_PER_VIEW texels, and the sample is uniform
    over those (as reservoir sampling would keep), but which texels it holds depends on each
    texel alone. A random draw per view made the whole sample, and the light, change when any
    view saw one texel more or less (+-0.2 dB of texture PSNR under depths moved by 1e-7)."""

    def __init__(self, order: int = ORDER, samples: int = SAMPLES, seed: int = 0):
        self.order, self.samples, self.seed = order, samples, seed
        self._key = np.zeros(0)
        self._colour = np.zeros((0, 3), np.float32)
        self._normal = np.zeros((0, 3), np.float32)
        self._weight = np.zeros(0, np.float32)
        self._views = 0
        self._fitted_at = 0
        self._model: LightModel | None = None

    def add(self, texels: np.ndarray, colour: np.ndarray, normals: np.ndarray,
            weights: np.ndarray | None = None) -> None:
        """One view's observed colour (M, 3) 0-255 at unit normals (M, 3), camera space, of the
        atlas texels (M,) (distinct); weights (M,): how well each was seen (view.py's weight),
        which the fit takes squared.

        Squared because a texel seen obliquely or near the outline has the least reliable
        normal, and a wrong normal misleads the light itself, not only its own texel
        (measured, against the weight as it is: +1.4 dB re-rendered on the real video; on the
        sample +1.4 dB of texture PSNR with unrefined estimated poses, none once the key
        frames are refined, +0.05 dB with true poses)."""
        # A pair is offered when its stretched key is under 1 (about SAMPLES_PER_VIEW of a view),
        # and enters when it is also under the largest key kept in a full sample.
        key = sample_keys(texels, self._views, self.seed) * max(1.0, len(texels) / SAMPLES_PER_VIEW)
        self._views += 1
        pick = _smallest(key, self.samples, self._key[-1] if len(self._key) == self.samples else 1.0)
        c = np.asarray(colour, np.float32)[pick]
        n = np.asarray(normals, np.float32)[pick]
        w = np.ones(len(c), np.float32) if weights is None else np.asarray(weights, np.float32)[pick] ** 2
        key = np.concatenate([self._key, key[pick]])
        keep = _smallest(key, self.samples, np.inf)
        keep = keep[np.argsort(key[keep])]  # in order of key: the last is the bar to enter
        self._key = key[keep]
        self._colour = np.concatenate([self._colour, c])[keep]
        self._normal = np.concatenate([self._normal, n])[keep]
        self._weight = np.concatenate([self._weight, w])[keep]

    def refit(self) -> LightModel:
        """Fit over every sample kept (a no-op when nothing was added since the last fit)."""
        if self._model is None or self._views != self._fitted_at:
            if len(self._weight) == 0:
                raise ValueError("Lighting: no view was added")
            n = self._normal / np.maximum(np.linalg.norm(self._normal, axis=1, keepdims=True), 1e-9)
            self._model = fit_light(self._colour, n, self._weight, self.order)
            self._fitted_at = self._views
        return self._model


def _smallest(key: np.ndarray, count: int, below: float) -> np.ndarray:
    """Indices of the (at most) count smallest of key (M,) that are under below, in no order."""
    under = np.flatnonzero(key < below)
    if len(under) <= count:
        return under
    return under[np.argpartition(key[under], count - 1)[:count]]
