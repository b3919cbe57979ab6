"""The views merged into one texture so far: per texel, the best views' colour, normal, weight.

Colours are kept as the camera saw them and delit when the texture is asked
for, with the session's lighting as fitted over all views so far; the per-texel
maths is texels.py's.
"""

from __future__ import annotations

import numpy as np

from vrmi.texture.atlas import Atlas
from vrmi.texture.fill import push_pull
from vrmi.texture.shading import Lighting
from vrmi.texture.texels import GAIN_GRID, SEEN_WEIGHT, confidence, fused_albedo, weakest_slots

STATE_BYTES_MAX = 512 << 20  # the views kept per texel are cut to stay within this ...
MIN_SLOTS = 4  # ... but not below this many
SLOT_BYTES = 18  # per slot and texel: float16 colour and normal, float32 weight, uint16 view


class TextureState:
    """The best `slots` views of every texel: colour, normal (N, slots, 3) float16, weight
    (N, slots) float32, view (N, slots) uint16 (which view a slot holds, mod 65536), a texel's
    slots side by side and in no order (weight 0: empty)."""

    def __init__(self, atlas: Atlas, slots: int = 16, agree: float = 14.0, sharpen: float = 1.0):
        n = len(atlas.index)
        self.atlas, self.agree, self.sharpen = atlas, agree, sharpen
        # 111 MB at 1024^2 with 16 slots: big textures keep fewer views.
        slots = min(slots, max(MIN_SLOTS, STATE_BYTES_MAX // (SLOT_BYTES * n)))
        # float16 holds 0-255 to 1/8 of a grey level: half the memory of 16 views of 4e5 texels.
        self.colour = np.zeros((n, slots, 3), np.float16)
        self.normal = np.zeros((n, slots, 3), np.float16)
        self.weight = np.zeros((n, slots), np.float32)
        self.view = np.zeros((n, slots), np.uint16)
        self._best = np.zeros(n, np.float32)  # weight.max(1), kept as views come
        rows, cols = np.divmod(atlas.index, atlas.size)
        grid = GAIN_GRID
        self._cell = (rows * grid // atlas.size * grid + cols * grid // atlas.size).astype(np.int32)
        self.lighting = Lighting()
        self.views = 0

    @property
    def slots(self) -> int:
        return self.weight.shape[1]

    @property
    def w1(self) -> np.ndarray:
        """(N,) the best weight each texel was seen with, 0 if never."""
        return self._best

    def add(self, texels: np.ndarray, colour: np.ndarray, normal: np.ndarray,
            weight: np.ndarray) -> None:
        """Merge one view: texels (M,) distinct atlas indices, colour (M, 3) as seen, normal
        (M, 3), weight (M,). A view that saw no texel is not counted."""
        if len(texels) == 0:
            return
        k = min(self.slots, self.views + 1)
        rows, s = weakest_slots(self.weight[texels, :k], weight)
        t = texels[rows]
        self.weight[t, s] = weight[rows]
        self._best[t] = np.maximum(self._best[t], weight[rows])
        # Cast first: a fancy assignment that converts on the way is several times slower.
        self.colour[t, s] = colour[rows].astype(np.float16)
        self.normal[t, s] = normal[rows].astype(np.float16)
        self.view[t, s] = self.views % 65536
        self.lighting.add(texels, colour, normal, weight)
        self.views += 1

    def albedo(self) -> np.ndarray:
        """(N, 3) float32: per texel, the views that agree with the consensus, averaged, each
        view's level matched to it first (vrmi.texture.texels.fused_albedo)."""
        if self.views == 0:
            return np.zeros((len(self._best), 3), np.float32)
        return fused_albedo(self.colour, self.normal, self.weight, self.view, self._cell,
                                   self.atlas.size, self.lighting.refit(), self.views,
                                   self.agree, self.sharpen)

    def seen(self) -> np.ndarray:
        """(N,) bool: the texels seen at SEEN_WEIGHT or more."""
        return self.w1 >= SEEN_WEIGHT

    def texture(self) -> np.ndarray:
        """(T, T, 3) uint8 BGR, unseen texels and the gutter filled."""
        a = self.atlas
        seen = self.seen()
        colour = a.scatter(np.where(seen[:, None], self.albedo(), 0).astype(np.float32))
        filled = push_pull(colour, a.scatter(seen.astype(np.float32)))
        return np.clip(np.rint(filled), 0, 255).astype(np.uint8)

    def confidence(self) -> np.ndarray:
        """(T, T) uint8: 0 never seen (filled in), 255 seen at >= FULL_CONFIDENCE weight."""
        return self.atlas.scatter(confidence(self.w1) * self.seen())

    def coverage(self) -> dict[str, float]:
        """Share of the palm's and the back's surface area seen, 0-1."""
        a, seen = self.atlas, self.seen()
        out = {}
        for name, side in (("palm", a.palm), ("back", ~a.palm)):
            area = a.area[side]
            out[name] = float(area[seen[side]].sum() / max(area.sum(), 1e-12))
        out["total"] = float(a.area[seen].sum() / max(a.area.sum(), 1e-12))
        return out
