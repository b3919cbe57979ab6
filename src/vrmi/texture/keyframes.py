"""Key frames: which frames of a video feed the texture, and each one's partial texture.

KeyFrameChooser picks the frames (FusionOptions' rules: motion, time, blur);
a fuser keeps each key frame as seen (SeenKeyFrame, in KeptKeyFrames) and
delights it into a KeyFrame when the partials are asked for.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

from vrmi.hand import HandModel, RestHand
from vrmi.pose.refine import tracked_pose
from vrmi.records import PoseFrame
from vrmi.render.depth import pixel_box
from vrmi.texture.atlas import Atlas
from vrmi.texture.options import FusionOptions
from vrmi.texture.shading import Lighting, LightModel
from vrmi.texture.texels import confidence
from vrmi.texture.view import ViewSample

# Key frames kept for their partial textures (~2 MB each at 1024^2): past this many (a minute
# or more of a moving hand) every other one is let go, evenly, and from then on only every
# second (fourth, ...) is kept. The fused texture still takes every key frame.
KEYFRAMES_KEPT = 600


def sharpness(image: np.ndarray, box: tuple[int, int, int, int], length: int | None = None) -> float:
    """Variance of the Laplacian of the grey image inside box (x0, y0, x1, y1), the crop first
    resampled so that its longer side is `length` px when given: blur lowers it."""
    x0, y0, x1, y1 = box
    crop = image[y0:y1, x0:x1]
    if crop.size == 0:
        return 0.0
    grey = cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY) if crop.ndim == 3 else crop
    if length is not None:
        s = length / max(grey.shape)
        grey = cv2.resize(grey, None, fx=s, fy=s,
                          interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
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
        out[self.texels, 3] = confidence(self.weight)
        return atlas.scatter(out)


def delit(light: LightModel, time_s: float, texels: np.ndarray, colour: np.ndarray,
          normal: np.ndarray, weight: np.ndarray, sharpness: float,
          coverage: dict | None = None) -> KeyFrame:
    """A key frame's partial from what it saw: texels (M,) atlas indices, colour (M, 3) BGR as
    seen, normal (M, 3) camera space, weight (M,), delit with light."""
    albedo = light.albedo(colour, normal)
    return KeyFrame(float(time_s), texels.astype(np.int32, copy=False),
                    np.clip(np.rint(albedo), 0, 255).astype(np.uint8), weight, sharpness,
                    {} if coverage is None else coverage)


@dataclass
class SeenKeyFrame:
    """A key frame as the camera saw it, kept until its partial is asked for: it is delit then,
    with the lighting fitted over every view so far (docs/texture.md, step 5)."""

    time_s: float
    texels: np.ndarray  # (M,) int32 atlas texel indices
    colour: np.ndarray  # (M, 3) uint8 BGR as seen
    normal: np.ndarray  # (M, 3) int8: unit normals x 127, camera space
    weight: np.ndarray  # (M,) float32
    sharpness: float
    coverage: dict

    @classmethod
    def of_view(cls, time_s: float, view: ViewSample, weight: np.ndarray, sharpness: float,
                coverage: dict) -> SeenKeyFrame:
        """One view compacted: colour to uint8, normals to int8; weight (M,) as merged."""
        return cls(float(time_s), view.texels.astype(np.int32),
                   np.clip(np.rint(view.colour), 0, 255).astype(np.uint8),
                   np.rint(view.normal * 127).astype(np.int8), weight, float(sharpness), coverage)

    def delit(self, light: LightModel) -> KeyFrame:
        return delit(light, self.time_s, self.texels, self.colour,
                     self.normal.astype(np.float32) / 127, self.weight, self.sharpness, self.coverage)


class KeptKeyFrames:
    """The key frames kept for their partials: all of them up to KEYFRAMES_KEPT, then one in two
    (four, ...), evenly."""

    def __init__(self) -> None:
        self._kept: list[SeenKeyFrame] = []
        self._count, self._step = 0, 1  # key frames offered; one in _step kept

    def offer(self, make: Callable[[], SeenKeyFrame]) -> None:
        """Count one key frame, and keep it (built by make()) when it is one in the step."""
        if self._count % self._step == 0:
            self._kept.append(make())
            if len(self._kept) > KEYFRAMES_KEPT:
                self._kept, self._step = self._kept[::2], 2 * self._step
        self._count += 1

    def delit(self, lighting: Lighting) -> list[KeyFrame]:
        """The kept key frames' partials, all delit with one light: the session's, as it is now
        (none is fitted before a view has been merged, nor needed)."""
        if not self._kept:
            return []
        light = lighting.refit()
        return [k.delit(light) for k in self._kept]


class KeyFrameChooser:
    """Which tracked frames of a video feed the texture (FusionOptions' rules).

    A frame is a candidate once the hand turned or moved enough since the last key frame
    (or enough time passed), and is rejected as motion-blurred when its Laplacian variance
    inside the hand is below blur_ratio of the recent candidates' median. The fuser takes
    the frames it chooses; the pose refinement refines the same frames
    (vrmi.pose.refine.refine_track's `also`).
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

    def pick(self, frame: PoseFrame, image: np.ndarray) -> bool:
        """consider() and take() in one, for refine_track's `also`: frame a tracked PoseFrame,
        image its picture. True for a key frame, whose relative sharpness is kept in
        chosen[frame.index] (for TextureFuser.add_key)."""
        quats, translation = tracked_pose(frame)
        got = self.consider(image, quats, translation, frame.time_s)
        if got is None:
            return False
        self.take(quats, translation, frame.time_s)
        self.chosen[frame.index] = got[1]
        return True
