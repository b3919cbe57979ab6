"""Views into one texture: the views that agree, averaged; the ones that do not, left out.

Averaging every view that saw a texel blurs the skin (poses are never
exact, so the views disagree by a pixel or two); taking only the best view
leaves hard seams where the best view changes and keeps whatever that one
view got wrong. The fusion keeps, per texel, the `slots` best views' colour,
normal and weight, and outputs the average of those that agree with their
weighted median (see TextureState.albedo), each weighted by how well it saw
the texel: crisp where views disagree, noise averaged where they agree,
blended at the seams where the best view changes.

TextureFuser does this online over a video: key frames are chosen by
motion and sharpness, each is extracted (view.py), its lighting removed
(shading.py) and merged; coverage is known at any time, and texture() fills
what no frame saw (fill.py). In background mode the extraction runs in a
child process at a lower priority: a thread would share the interpreter's
lock with the pose pipeline and slow it by a quarter on two cores.
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import time
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter

from vrmi.hand import HandModel, RestHand
from vrmi.texture.atlas import Atlas, build_atlas
from vrmi.texture.fill import push_pull
from vrmi.texture.shading import Lighting
from vrmi.texture.view import ViewSample, extract_view, pixel_box

SEEN_WEIGHT = 0.1  # a texel counts as seen from this weight up (view.py's units)
FULL_CONFIDENCE = 1.0  # weight of confidence 255: 1 px per mm head-on, away from the outline
WORKER_NICE = 19  # the background worker yields to everything: the texture waits, the poses never do
CROP_PAD_PX = 8  # around the hand's box in the crop a key frame travels to the worker as
WORKER_CLOSE_S = 60.0  # close() waits this long for the worker to finish, then kills it
# Each view's large-scale level is matched to the consensus (TextureState._match_levels): measured
# over the texels it saw at >= GAIN_MIN_WEIGHT, on a GAIN_GRID^2 grid over the map, smoothed
# by GAIN_SIGMA cells (32 texels at 1024^2, ~9 mm of skin); where it saw less than
# GAIN_SUPPORT of weight per texel around, the correction fades out.
GAIN_MIN_WEIGHT = 0.5
GAIN_GRID = 128
GAIN_SIGMA = 4.0
GAIN_SUPPORT = 0.3
GAIN_RANGE = (0.5, 2.0)
STATE_BYTES_MAX = 512 << 20  # the views kept per texel are cut to stay within this ...
MIN_SLOTS = 4  # ... but not below this many
# Key frames kept for their partial textures (~2 MB each at 1024^2): past this many (a minute
# or more of a moving hand) every other one is let go, evenly, and from then on only every
# second (fourth, ...) is kept. The fused texture still takes every key frame.
KEYFRAMES_KEPT = 600


class TextureState:
    """The best `slots` views of every texel: raw colour, normal and weight, (N, slots, ...)
    with a texel's slots side by side and in no order (weight 0: empty).

    Colours are kept as the camera saw them and delit when the texture is
    asked for, with the session's lighting as fitted over all views so far.
    """

    def __init__(self, atlas: Atlas, slots: int = 16, agree: float = 14.0, sharpen: float = 1.0):
        n = len(atlas.index)
        self.atlas, self.agree, self.sharpen = atlas, agree, sharpen
        # 18 bytes per slot and texel: 111 MB at 1024^2; big textures keep fewer views.
        slots = min(slots, max(MIN_SLOTS, STATE_BYTES_MAX // (18 * n)))
        # float16 holds 0-255 to 1/8 of a grey level: half the memory of 16 views of 4e5 texels.
        self.colour = np.zeros((n, slots, 3), np.float16)
        self.normal = np.zeros((n, slots, 3), np.float16)
        self.weight = np.zeros((n, slots), np.float32)
        self.view = np.zeros((n, slots), np.uint16)  # which view a slot holds (mod 65536)
        self._best = np.zeros(n, np.float32)  # weight.max(1), kept as views come
        rows, cols = np.divmod(atlas.index, atlas.size)
        self._cell = (rows * GAIN_GRID // atlas.size * GAIN_GRID
                      + cols * GAIN_GRID // atlas.size).astype(np.int32)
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
        """Merge one view: texels (M,) atlas indices, colour (M, 3) as seen, normal (M, 3), weight (M,).
        A view that saw no texel is not counted."""
        if len(texels) == 0:
            return
        k = min(self.slots, self.views + 1)
        # The new view takes the weakest slot where it weighs more (an earlier view wins a tie).
        slot_w = self.weight[texels, :k]
        weakest = slot_w.argmin(1)
        upd = np.flatnonzero(weight > slot_w[np.arange(len(texels)), weakest])
        t, s = texels[upd], weakest[upd]
        self.weight[t, s] = weight[upd]
        self._best[t] = np.maximum(self._best[t], weight[upd])  # a view's texels are distinct
        # Cast first: a fancy assignment that converts on the way is several times slower.
        self.colour[t, s] = colour[upd].astype(np.float16)
        self.normal[t, s] = normal[upd].astype(np.float16)
        self.view[t, s] = self.views % 65536
        self.lighting.add(colour, normal, weight)
        self.views += 1

    def albedo(self) -> np.ndarray:
        """(N, 3) float32: per texel, the views that agree with the consensus, averaged.

        The consensus is the weighted median of the views' albedo luminance, so
        one outlying view (misaligned by a freckle's width, the rim of a highlight)
        cannot set it, even when it is the best one. Views within `agree` grey levels
        of it are averaged with weights (w / w_best)^sharpen: noise, the video
        codec's blocks and the per-view error of the lighting average out over many
        views (measured: 16 slots against 4 gain 0.3 dB of texture PSNR with true
        poses and 1.4 dB with estimated ones); views outside it are left out, so
        detail is never blurred by disagreeing views. Where the best view changes (a
        seam) the neighbouring views have near-equal weights and are blended.
        This is done twice: the first result is the consensus each view's large-scale
        level is matched to (_match_levels) before the second.
        """
        n = self.weight.shape[0]
        if self.views == 0:
            return np.zeros((n, 3), np.float32)
        k = min(self.slots, self.views)  # slots past the number of views are empty
        weight = np.ascontiguousarray(self.weight[:, :k].T)  # (k, N): one row per pass below
        light = self.lighting.refit()
        # One pass over the slots in use (float32); an empty texel has colour 0, albedo 0.
        alb = light.albedo(self.colour[:, :k].reshape(-1, 3).astype(np.float32),
                           self.normal[:, :k].reshape(-1, 3).astype(np.float32)).reshape(n, k, 3)
        consensus = self._agreeing_mean(alb, weight)
        if self.views < 2:
            return consensus
        self._match_levels(alb, consensus, weight)
        return self._agreeing_mean(alb, weight)

    def _agreeing_mean(self, alb: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """alb (N, k, 3) per slot, weight (k, N) -> (N, 3): see albedo()."""
        seen = weight > 0
        lum = np.ascontiguousarray((alb @ _LUMA).T)
        w = (weight / np.maximum(weight.max(0), 1e-9)) ** np.float32(self.sharpen)
        # The median is one of the views, so at least that one agrees wherever a view saw.
        w *= seen & (np.abs(lum - _weighted_median(lum, weight * seen)) <= self.agree)
        w = w.T
        return np.einsum("nk,nkc->nc", w, alb) / np.maximum(w.sum(1), 1e-9)[:, None]

    def _match_levels(self, alb: np.ndarray, consensus: np.ndarray, weight: np.ndarray,
                      chunk: int = 32) -> None:
        """Scale each view's albedo alb (N, k, 3, in place) by a smooth gain field that brings
        its large-scale level to the consensus (N, 3), per colour channel.

        A view's delighting errs smoothly over the skin: a pose or shape error tilts the
        normals of a whole finger, a camera's exposure and white balance drift between frames.
        Errors that differ from view to view then make the views disagree by more than
        `agree`, and the agreeing mean averages few of them. Matching their levels first
        (as colour map optimisation does, Zhou & Koltun 2014) averages them out while the
        detail still comes from the views that agree. The gain is measured over the texels
        a view saw well (GAIN_MIN_WEIGHT: its oblique and outline texels are the least
        reliable) and fades to 1 where it saw little (measured on the sample: +0.56 dB with
        estimated poses, -0.05 with true poses, against none). It is a weighted mean, so
        detail a view has wrong pulls its level too, in proportion: 2 % of its texels 40 grey
        levels off move it by about 0.5 %, half of them 60 off by some 23 % (and then the
        agreement rule leaves the whole view out). Leaving texels far off the consensus out of
        the measure also left out real level errors: +0.38 dB instead of +0.56.
        """
        k = alb.shape[1]
        flat = alb.reshape(-1, 3)  # a view of alb: slot s of texel t is row t * k + s
        ids = self.view[:, :k].ravel()
        w_all = weight.T.ravel()
        used = w_all >= GAIN_MIN_WEIGHT
        cells = GAIN_GRID * GAIN_GRID
        per_cell = (self.atlas.size / GAIN_GRID) ** 2  # texels
        present = np.flatnonzero(np.bincount(ids[used], minlength=1))
        local = np.full(int(ids.max()) + 1, -1, np.int32)
        local[present] = np.arange(len(present))
        view = local[ids]  # -1: a view that saw nothing well keeps its level
        cell = np.repeat(self._cell, k)
        for first in range(0, len(present), chunk):
            views = min(chunk, len(present) - first)
            at = np.flatnonzero((view >= first) & (view < first + views))  # this group's slots
            key = (view[at] - first) * cells + cell[at]  # (view in the group, cell)
            good = used[at]
            pick, key_good = at[good], key[good]
            w = w_all[pick].astype(np.float64)
            cons, own = consensus[pick // k], flat[pick]
            flat[at] *= _gain_field(key_good, w, cons, own, views, per_cell)[key]

    def seen(self) -> np.ndarray:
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
        c = np.clip(self.w1 / FULL_CONFIDENCE, 0, 1) * self.seen()
        return self.atlas.scatter(np.rint(c * 255).astype(np.uint8))

    def coverage(self) -> dict[str, float]:
        """Share of the palm's and the back's surface area seen, 0-1."""
        a, seen = self.atlas, self.seen()
        out = {}
        for name, side in (("palm", a.palm), ("back", ~a.palm)):
            area = a.area[side]
            out[name] = float(area[seen[side]].sum() / max(area.sum(), 1e-12))
        out["total"] = float(a.area[seen].sum() / max(a.area.sum(), 1e-12))
        return out


_LUMA = np.array([0.114, 0.587, 0.299], np.float32)  # BGR


def _gain_field(key: np.ndarray, w: np.ndarray, cons: np.ndarray, own: np.ndarray, views: int,
                per_cell: float) -> np.ndarray:
    """Per (view, cell) key (M,) with weights w (M,), the consensus cons (M, 3) and a view's own
    albedo own (M, 3) -> gains (views * GAIN_GRID^2, 3): the smoothed ratio of their
    weighted sums, faded to 1 where the view's weight is thin (see _match_levels)."""
    size = views * GAIN_GRID * GAIN_GRID
    sums = np.empty((7, size))
    sums[0] = np.bincount(key, w, size)
    for c in range(3):
        sums[1 + c] = np.bincount(key, w * cons[:, c], size)
        sums[4 + c] = np.bincount(key, w * own[:, c], size)
    grids = gaussian_filter(sums.reshape(7, views, GAIN_GRID, GAIN_GRID),
                            (0, 0, GAIN_SIGMA, GAIN_SIGMA), mode="constant")
    support = np.clip(grids[0] / (GAIN_SUPPORT * per_cell), 0, 1)
    ratio = np.clip(grids[1:4] / np.maximum(grids[4:7], 1e-6), *GAIN_RANGE)
    return (1 + (ratio - 1) * support).reshape(3, -1).T.astype(np.float32)


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Per column of (K, N) values, the weighted median (weights 0: left out; inf if none):
    the smallest value with at least half the column's weight at or below it."""
    order = np.argsort(values, axis=0, kind="stable")
    v = np.take_along_axis(values, order, 0)
    below = np.cumsum(np.take_along_axis(weights, order, 0), axis=0)
    total = below[-1]
    # The first sorted value whose cumulated weight reaches half: one with weight of its own.
    first = np.argmax(below >= 0.5 * total, axis=0)
    out = v[first, np.arange(v.shape[1])]
    return np.where(total > 0, out, np.inf).astype(values.dtype, copy=False)


def sharpness(image: np.ndarray, box: tuple[int, int, int, int]) -> float:
    """Variance of the Laplacian of the grey image inside box (x0, y0, x1, y1): blur lowers it."""
    x0, y0, x1, y1 = box
    crop = image[y0:y1, x0:x1]
    if crop.size == 0:
        return 0.0
    grey = cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY) if crop.ndim == 3 else crop
    return float(cv2.Laplacian(grey, cv2.CV_32F).var())


def sharpness_factor(rel_sharp: float) -> float:
    """What a key frame's view weights are multiplied by, from its sharpness over the recent
    median: a sharper-than-usual frame wins ties against a softer one, within 0.7-1.3."""
    return float(np.clip(rel_sharp, 0.7, 1.3))


def _rotation_deg(q1: np.ndarray, q2: np.ndarray) -> float:
    """Angle between two unit quaternions (x, y, z, w), degrees."""
    d = abs(float(np.dot(q1 / np.linalg.norm(q1), q2 / np.linalg.norm(q2))))
    return float(np.degrees(2 * np.arccos(min(d, 1.0))))


@dataclass
class KeyFrame:
    """One key frame's partial texture, kept compact for texture over time."""

    time_s: float
    texels: np.ndarray  # (M,) int32 atlas texel indices
    albedo: np.ndarray  # (M, 3) uint8 BGR
    weight: np.ndarray  # (M,) float32
    sharpness: float
    coverage: dict = field(default_factory=dict)

    def image(self, atlas: Atlas) -> np.ndarray:
        """(T, T, 4) uint8 BGRA: the albedo this key frame saw, alpha = confidence, 0 unseen."""
        out = np.zeros((len(atlas.index), 4), np.uint8)
        out[self.texels, :3] = self.albedo
        out[self.texels, 3] = np.rint(np.clip(self.weight / FULL_CONFIDENCE, 0, 1) * 255)
        return atlas.scatter(out)


@dataclass
class _SeenKeyFrame:
    """A key frame as the camera saw it, kept until its partial is asked for: it is delit
    then, with the lighting fitted over every view so far. The lighting known when it came
    rests, early in a video, on a view or two; delit with it, the sample's first five key
    frames' partials were 1.9 dB further from the true skin (26.6 against 28.5 dB, without
    exposure matching), all of them 0.8 dB (median 30.2 against 31.0)."""

    time_s: float
    texels: np.ndarray  # (M,) int32 atlas texel indices
    colour: np.ndarray  # (M, 3) uint8 BGR as seen
    normal: np.ndarray  # (M, 3) int8: unit normals x 127, camera space
    weight: np.ndarray  # (M,) float32
    sharpness: float
    coverage: dict

    def delit(self, light) -> KeyFrame:
        albedo = light.albedo(self.colour, self.normal.astype(np.float32) / 127)
        return KeyFrame(self.time_s, self.texels, np.clip(np.rint(albedo), 0, 255).astype(np.uint8),
                        self.weight, self.sharpness, self.coverage)


@dataclass(frozen=True)
class FusionOptions:
    size: int = 1024  # texture resolution (T x T)
    min_gap_s: float = 0.1  # at most 10 key frames per second
    max_gap_s: float = 1.0  # at least one key frame per second while the hand is tracked
    min_turn_deg: float = 7.0  # a new key frame once the hand turned or bent this much
    min_shift_m: float = 0.02  # ... or moved this far
    blur_ratio: float = 0.45  # reject frames less sharp than this share of the recent median
    edge_px: float = 6.0  # see view.py
    slots: int = 16  # views kept per texel (see TextureState)
    agree: float = 14.0  # grey levels
    sharpen: float = 1.0
    keep_keyframes: bool = True  # keep per-key-frame partial textures (texture over time)
    background: bool = False  # extract in a worker process; add() never waits for it


class KeyFrameChooser:
    """Which tracked frames of a video feed the texture (FusionOptions' rules).

    A frame is a candidate once the hand turned or moved enough since the last key frame
    (or enough time passed), and is rejected as motion-blurred when its Laplacian variance
    inside the hand is below blur_ratio of the recent candidates' median. The fuser takes
    the frames it chooses; the alignment refines the same frames (refine_track's `also`).
    """

    def __init__(self, model: HandModel, rest: RestHand, K: np.ndarray, width: int,
                 height: int, options: FusionOptions | None = None):
        self.options = options or FusionOptions()
        self.model, self.rest, self.K = model, rest, np.asarray(K, np.float64)
        self.width, self.height = int(width), int(height)
        self._last: tuple[float, np.ndarray, np.ndarray] | None = None
        self._sharp: list[float] = []
        self.frames_seen = 0
        self.frames_rejected_blur = 0
        self.chosen: dict[int, float] = {}  # pick(): frame index -> relative sharpness

    def _changed(self, time_s: float, quats: np.ndarray, translation: np.ndarray) -> bool:
        if self._last is None:
            return True
        t0, q0, tr0 = self._last
        dt = time_s - t0
        if dt < self.options.min_gap_s:
            return False
        if dt >= self.options.max_gap_s:
            return True
        turn = max(_rotation_deg(a, b) for a, b in zip(q0, quats))
        shift = float(np.linalg.norm(np.asarray(translation) - tr0))
        return turn >= self.options.min_turn_deg or shift >= self.options.min_shift_m

    def consider(self, frame_bgr: np.ndarray, quats: np.ndarray, translation: np.ndarray,
                 time_s: float) -> tuple[np.ndarray, float] | None:
        """(posed vertices (V, 3), sharpness over the recent median) when the frame would be a
        key frame, else None; it counts as the last key frame only once take() is called."""
        self.frames_seen += 1
        if not self._changed(time_s, quats, translation):
            return None
        verts, _ = self.model.pose(self.rest, quats, translation)
        s = sharpness(frame_bgr, pixel_box(verts, self.K, self.width, self.height, pad=0))
        self._sharp.append(s)
        recent = float(np.median(self._sharp[-30:]))
        if s < self.options.blur_ratio * recent:
            self.frames_rejected_blur += 1
            return None
        return verts, s / max(recent, 1e-9)

    def take(self, quats: np.ndarray, translation: np.ndarray, time_s: float) -> None:
        self._last = (time_s, np.array(quats, np.float64), np.array(translation, np.float64))

    def pick(self, frame, image: np.ndarray) -> bool:
        """consider() and take() in one, for refine_track's `also`: frame a tracked PoseFrame,
        image its picture. True for a key frame, whose relative sharpness is kept in
        chosen[frame.index] (for TextureFuser.add_key)."""
        got = self.consider(image, frame.quats, frame.translation, frame.time_s)
        if got is None:
            return False
        self.take(frame.quats, frame.translation, frame.time_s)
        self.chosen[frame.index] = got[1]
        return True


class TextureFuser:
    """Online texture fusion for the pose pipeline.

    fuser = TextureFuser(model, rest, K, width, height)
    for each tracked frame: fuser.add(bgr, quats, translation, time_s)
    fuser.texture(), fuser.confidence(), fuser.coverage(), fuser.keyframes()
    In background mode the merged views live in the worker process: results
    are asked of it (after every key frame handed in), and close() ends it.
    """

    def __init__(self, model: HandModel, rest: RestHand, K: np.ndarray, width: int,
                 height: int, size: int = 1024, options: FusionOptions | None = None):
        self.options = options or FusionOptions(size=size)
        self.model, self.rest, self.K = model, rest, np.asarray(K, np.float64)
        self.width, self.height = int(width), int(height)
        self.atlas = build_atlas(model, self.options.size)
        o = self.options
        self.chooser = KeyFrameChooser(model, rest, self.K, self.width, self.height, o)
        self._worker: _Worker | None = None
        if o.background:
            # The worker's fuser is of this fuser's class (a subclass's extraction runs there).
            self._worker = _Worker(type(self), model, rest, self.K, self.width, self.height,
                                   replace(o, background=False))
        else:
            self.state = TextureState(self.atlas, o.slots, o.agree, o.sharpen)
            self._keys: list[_SeenKeyFrame] = []
            self._key_count, self._key_step = 0, 1  # key frames merged; one in _key_step kept

    # ---------------------------------------------------------------- key frames

    def add(self, frame_bgr: np.ndarray, quats: np.ndarray, translation: np.ndarray,
            time_s: float) -> bool:
        """Offer one tracked frame. Returns True when it is used as a key frame.

        frame_bgr: (H, W, 3) uint8; quats: (J, 4) (x, y, z, w); translation: (3,) m.
        Cheap for a frame that is not a key frame (one posing, one Laplacian).
        In background mode a key frame is handed to the worker, and dropped
        (False) while the worker is still busy with the previous one; a key frame
        the worker fails on is left out and its exception raised by the next
        flush() (or any of the results, or close()).
        """
        self._check_open("add")
        chosen = self.chooser.consider(frame_bgr, quats, translation, time_s)
        if chosen is None:
            return False
        verts, rel_sharp = chosen
        if not self._merge(frame_bgr, verts, time_s, rel_sharp):
            return False
        self.chooser.take(quats, translation, time_s)
        return True

    def add_key(self, frame_bgr: np.ndarray, quats: np.ndarray, translation: np.ndarray,
                time_s: float, rel_sharp: float = 1.0) -> bool:
        """Merge a frame chosen as a key frame elsewhere (a KeyFrameChooser with these
        options: `vrmi process` chooses them while refining, so that the frames refined are
        the frames fused). rel_sharp: its sharpness over the recent median, as the chooser
        gave it. False when the worker was busy and dropped it, as for add()."""
        self._check_open("add_key")
        verts, _ = self.model.pose(self.rest, quats, translation)
        return self._merge(frame_bgr, verts, time_s, rel_sharp)

    def _merge(self, frame_bgr, verts, time_s, rel_sharp) -> bool:
        if self._worker is not None:
            # Only the hand's box travels to the worker: a fifth of a 640x480 frame's bytes.
            x0, y0, x1, y1 = pixel_box(verts, self.K, self.width, self.height, pad=CROP_PAD_PX)
            job = (frame_bgr[y0:y1, x0:x1], verts, time_s, rel_sharp, None, (x0, y0))
            return self._worker.submit(job)
        self._extract(frame_bgr, verts, time_s, rel_sharp)
        return True

    @property
    def frames_seen(self) -> int:
        return self.chooser.frames_seen

    @property
    def frames_rejected_blur(self) -> int:
        return self.chooser.frames_rejected_blur

    def add_view(self, image: np.ndarray, vertices: np.ndarray, time_s: float = 0.0,
                 mask: np.ndarray | None = None) -> ViewSample:
        """Merge one posed view unconditionally (the two-photo method, tests). Returns its sample.
        Foreground mode only."""
        if self._worker is not None:
            raise RuntimeError("add_view: the fuser runs in the background; use add()")
        return self._extract(image, vertices, time_s, 1.0, mask)

    def _extract(self, image, vertices, time_s, rel_sharp, mask=None, origin=(0, 0)) -> ViewSample:
        """origin: where image's top-left pixel lies in the camera's frame (a crop of it)."""
        K = self.K.copy()
        K[:2, 2] -= origin
        view = extract_view(self.atlas, vertices, K, image, self.options.edge_px, mask)
        if len(view.texels) < 50:
            return view
        weight = view.weight * sharpness_factor(rel_sharp)
        self.state.add(view.texels, view.colour, view.normal, weight)
        if self.options.keep_keyframes:
            if self._key_count % self._key_step == 0:
                self._keys.append(_SeenKeyFrame(
                    float(time_s), view.texels.astype(np.int32),
                    np.clip(np.rint(view.colour), 0, 255).astype(np.uint8),
                    np.rint(view.normal * 127).astype(np.int8), weight, float(rel_sharp),
                    self.state.coverage()))
                if len(self._keys) > KEYFRAMES_KEPT:
                    self._keys, self._key_step = self._keys[::2], 2 * self._key_step
            self._key_count += 1
        return view

    def _check_open(self, what: str) -> None:
        if self.options.background and self._worker is None:
            raise RuntimeError(f"{what}: the texture fuser's worker is closed")

    def flush(self) -> None:
        """Wait until the worker has merged every key frame handed to it.

        Raises the first exception the worker met on a key frame since the last request
        (flush or a result; that key frame is left out, the worker goes on with the next).
        """
        self._check_open("flush")
        if self._worker is not None:
            self._worker.ask(())

    def close(self) -> None:
        """Flush and stop the worker (it is stopped even when flush raises)."""
        if self._worker is not None:
            worker, self._worker = self._worker, None
            worker.close()

    # ---------------------------------------------------------------- results

    def results(self, *names: str) -> tuple:
        """Several results of the same merged views (one request to the worker): names from
        'texture', 'confidence', 'coverage', 'keyframes', 'views'."""
        self._check_open(", ".join(names))
        if self._worker is not None:
            got = self._worker.ask(names)
            return tuple(got[name] for name in names)
        return tuple(_RESULTS[name](self) for name in names)

    def _result(self, name: str):
        return self.results(name)[0]

    def texture(self) -> np.ndarray:
        """(T, T, 3) uint8 BGR albedo in the model's UV layout."""
        return self._result("texture")

    def confidence(self) -> np.ndarray:
        """(T, T) uint8, 0 where filled in (see TextureState.confidence)."""
        return self._result("confidence")

    def coverage(self) -> dict[str, float]:
        """{'palm', 'back', 'total'}: share of that surface seen, 0-1, once every key frame
        handed to the worker is merged (flush), like the other results."""
        return self._result("coverage")

    def keyframes(self) -> list[KeyFrame]:
        """Each key frame's partial texture so far, delit with the lighting fitted over every
        view merged (_SeenKeyFrame)."""
        return self._result("keyframes")

    @property
    def views(self) -> int:
        """Views merged so far (every key frame handed to the worker included)."""
        return self._result("views")


def _delit_keyframes(fuser: TextureFuser) -> list[KeyFrame]:
    """The kept key frames' partials, all delit with one light: the session's, as it is now
    (none is fitted before a view has been merged, nor needed)."""
    if not fuser._keys:
        return []
    light = fuser.state.lighting.refit()
    return [k.delit(light) for k in fuser._keys]


_RESULTS = {"texture": lambda f: f.state.texture(), "confidence": lambda f: f.state.confidence(),
            "coverage": lambda f: f.state.coverage(), "keyframes": _delit_keyframes,
            "views": lambda f: f.state.views}


class _Worker:
    """A TextureFuser in a child process, at WORKER_NICE: jobs in, results on request.

    One pipe, used under a lock: the child answers each job when it is merged
    (so the parent knows it is free) and each request after every job before it.
    The fuser's arguments go over the pipe, not as the process's arguments: a child
    that dies while starting is then a broken pipe, not a parent stuck writing them.
    """

    def __init__(self, *fuser_args) -> None:
        ctx = multiprocessing.get_context("spawn")  # forking a process with threads is unsafe
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child,), daemon=True, name="vrmi-texture")
        self._proc.start()
        child.close()
        self._lock = threading.Lock()
        self._pending = 0  # jobs sent, not yet answered
        self._send(("init", fuser_args))

    def _ended(self) -> RuntimeError:
        self._proc.join(1)
        return RuntimeError(f"texture worker process ended (exit code {self._proc.exitcode})")

    def _send(self, msg) -> None:
        try:
            self._conn.send(msg)
        except OSError:
            raise self._ended() from None

    def _recv(self, timeout: float | None = None):
        try:
            if timeout is not None and not self._conn.poll(timeout):
                raise TimeoutError(f"texture worker did not answer within {timeout:.0f} s")
            return self._conn.recv()
        except (EOFError, OSError):
            raise self._ended() from None

    def submit(self, job) -> bool:
        """Hand a key frame over, unless the worker is still busy with the last one or with
        a request for results (never waits for either: the caller is the pose pipeline)."""
        if not self._lock.acquire(blocking=False):
            return False
        try:
            while self._pending and self._conn.poll():
                self._recv()
                self._pending -= 1
            if self._pending:
                return False
            self._send(("job", job))
            self._pending += 1
            return True
        finally:
            self._lock.release()

    def ask(self, names: tuple[str, ...], timeout: float | None = None) -> dict:
        """The named results once every job sent is merged; raises the worker's error."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._lock:
            self._send(("ask", names))
            while True:
                left = None if deadline is None else max(0.0, deadline - time.monotonic())
                kind, *rest = self._recv(left)
                if kind == "done":
                    self._pending -= 1
                    continue
                error, results = rest
                if error is not None:
                    raise error
                return results

    def close(self) -> None:
        try:
            self.ask((), timeout=WORKER_CLOSE_S)
        finally:
            with self._lock:
                try:
                    self._conn.send(None)
                except OSError:
                    pass
                self._proc.join(10)
                if self._proc.is_alive():
                    self._proc.kill()
                    self._proc.join(5)
                self._conn.close()


def _serve(conn) -> None:
    """The worker process: build the fuser, merge jobs, answer requests, until None."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    try:
        os.nice(WORKER_NICE)
    except OSError:  # not permitted: plain priority
        pass
    try:
        kind, (cls, model, rest, K, width, height, options) = conn.recv()
    except EOFError:  # the parent is gone
        return
    fuser = cls(model, rest, K, width, height, options=options)
    error = None
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        if msg is None:
            return
        kind, payload = msg
        if kind == "job":
            try:
                fuser._extract(*payload)
            except Exception as e:  # noqa: BLE001 - kept for the next request; carry on
                error = error or e
            conn.send(("done",))
            continue
        try:
            results = {} if error else {name: _RESULTS[name](fuser) for name in payload}
        except Exception as e:  # noqa: BLE001 - sent to the parent, which raises it
            error, results = e, {}
        try:
            conn.send(("result", error, results))
        except Exception as e:  # noqa: BLE001 - an error or results that cannot be pickled
            conn.send(("result", RuntimeError(f"texture worker: cannot send its answer: {e}"), {}))
        error = None
