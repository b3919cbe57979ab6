"""The pose stage, one frame at a time, for a live stream.

vrmi.pose.sequence.track is offline (two passes: shape from key frames of the
whole recording first). Live there is no whole recording: the hand is fitted
with the model's mean shape scaled to the patient's hand length from the first
frame, key frames are collected as they come, and once enough are in, the
shape is fitted once, off the frame loop, and swapped in (the caller then
publishes the new model).
"""

from __future__ import annotations

from collections import Counter
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

from vrmi.hand import HandModel, HandShape, load_hand_model
from vrmi.hand.articulation import Articulation, build_articulation
from vrmi.pose.detector import Detection, HandDetector
from vrmi.pose.fit import PoseFitter, fit_shape, make_fitter
from vrmi.pose.smoothing import OneEuroSettings
from vrmi.pose.tracking import FrameTracker
from vrmi.records import Intrinsics, PoseFrame

SIDE_VOTES = 5  # detections to decide the hand's side on
KEY_FRAMES = 12
KEY_SCORE = 0.8
KEY_SPACING = 5  # frames between key frames, so they show different poses


class LiveTracker:
    """step(image, t) per frame -> a PoseFrame. .model/.art/.shape exist once the side is known.
    Make it and call it on one thread: its detector is MediaPipe's. detect=False: no detector,
    the detections come from elsewhere (a browser's) through step_detection."""

    def __init__(self, intrinsics: Intrinsics, hand_length_mm: float | None = None,
                 side: str | None = None, mano_path: str | None = None, mirrored: bool = False,
                 smoothing: OneEuroSettings | None = OneEuroSettings(), detect: bool = True) -> None:
        self.intrinsics, self.hand_length_mm, self.mano_path = intrinsics, hand_length_mm, mano_path
        self.detector = HandDetector(video=True, mirrored=mirrored) if detect else None
        self.model: HandModel | None = None
        self.shape: HandShape | None = None
        self.art: Articulation | None = None
        self._sides: Counter = Counter()
        self._forced_side = side
        self._smoothing = smoothing
        self._keys: list[tuple[np.ndarray, np.ndarray]] = []
        self._since_key = KEY_SPACING
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="vrmi-shape")
        self._shape_job: Future | None = None
        self.shape_fitted = False
        self._steps = 0

    def close(self) -> None:
        if self.detector is not None:
            self.detector.close()
        self._pool.shutdown(wait=False, cancel_futures=True)

    def _start(self, side: str) -> None:
        self.model = load_hand_model(side, self.mano_path)
        self.art = build_articulation(self.model)
        self._length, _ = self.model.scale_for(self.hand_length_mm)
        self.fitter = make_fitter(self.model, self.intrinsics.K, self._length, self.art)
        self.shape = self.fitter.shape
        self.tracker = FrameTracker(self.fitter, self._smoothing)

    def step(self, image: np.ndarray, t: float) -> tuple[PoseFrame, bool]:
        """One frame, t its time in seconds -> (its pose, numbered from 0 in the order of the
        steps; whether the shape changed since the last step)."""
        assert self.detector is not None, "a LiveTracker made with detect=False steps on detections"
        return self.step_detection(self.detector.detect(image), t)

    def step_detection(self, d: Detection | None, t: float) -> tuple[PoseFrame, bool]:
        """step, on a detection made elsewhere (None: no hand in the frame)."""
        index, self._steps = self._steps, self._steps + 1
        new_shape = self._collect_shape()
        if d is not None and self.model is None:
            self._sides[d.side] += 1
            if self._forced_side or sum(self._sides.values()) >= SIDE_VOTES:
                self._start(self._forced_side or self._sides.most_common(1)[0][0])
                new_shape = True
        if d is None or self.model is None:
            if self.model is not None:
                self.tracker.lost()
            return PoseFrame(index, t, False, 0.0), new_shape
        p = self.tracker.step(d, t)
        self._key_frame(d)
        quats = self.fitter.art.quats(p)
        return PoseFrame(index, t, True, d.score, quats, p[3:6].copy(), d.keypoints2d), new_shape

    def _key_frame(self, d: Detection) -> None:
        self._since_key += 1
        if self.shape_fitted or self._shape_job or d.score < KEY_SCORE or self._since_key < KEY_SPACING:
            return
        self._since_key = 0
        self._keys.append((d.keypoints2d, d.world))
        if len(self._keys) == KEY_FRAMES:
            # Its own fitter: fit_shape reshapes the fitter it is given as it goes.
            fitter = PoseFitter(self.fitter.model, self.fitter.art, self.fitter.shape, self.intrinsics.K)
            self._shape_job = self._pool.submit(fit_shape, fitter, self._keys, self._length)

    def _collect_shape(self) -> bool:
        if self._shape_job is None or not self._shape_job.done():
            return False
        shape, _ = self._shape_job.result()
        self._shape_job = None
        self.shape, self.shape_fitted = shape, True
        self.fitter.set_shape(shape)
        self.tracker.restart()
        return True
