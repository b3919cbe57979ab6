"""The live job for a patient whose browser detects the hand: the server fits the hand model
to each frame's landmarks (streaming/landmarks.py) as `vrmi patient` does to its own
detections, and the room gets the stream's hello, the fitted hand's model and a pose frame
per frame, as if the patient had sent them; with both hands in view, the second hand's model
(second_model) and its pose in the same frame (docs/protocol.md). Causal: the fit of a frame
uses only the frames before it (One Euro smoothing), as the live path does.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

from vrmi.capture.intrinsics import default_intrinsics
from vrmi.measure.angles import angle_frames
from vrmi.pipeline.handmodel import model_glb, stream_info
from vrmi.pipeline.tracker import LiveTracker
from vrmi.pose.detector import Detection, other_side
from vrmi.pose.hands import Slot, assign, distinct
from vrmi.records import AngleFrame
from vrmi.streaming import wire
from vrmi.streaming.landmarks import WireLandmarks
from vrmi.streaming.wire import WirePose

FPS = 30.0  # what a phone's camera sends; the hello's nominal rate


@dataclass(frozen=True)
class Fitted:
    pose: bytes | None  # a wire pose frame; None until the hand's side is known
    stream: dict | None = None  # a new hello, when the hand's model changed
    model: bytes | None = None  # its GLB, with the hello
    # The pose's joint angles (vrmi.measure.angles, as vrmi process stores them): index the
    # pose's sequence number, time_s from the fit's start.
    angles: AngleFrame | None = None
    # The second hand, once both have been in view: its GLB when its shape changed (the
    # room's second_model; its joints the hello's), its angles as the first's.
    second_model: bytes | None = None
    second_angles: AngleFrame | None = None


@dataclass(frozen=True)
class _HandStep:
    pose: WirePose | None  # None until the hand's side is known
    angles: AngleFrame | None = None
    new_shape: bool = False


class RemoteFit:
    """One room's fit, of up to two hands: each its own tracker (shape estimate and causal
    filter), the frame's detections given to them by continuity and side as pose/hands.py
    does offline. The second tracker starts when a second hand is first seen beside a first
    of known side, and is of the other side (two hands in view are a left and a right), so
    a one-hand stream costs what it did. hand_length_mm: the patient's, or None for the
    model's average (both hands)."""

    def __init__(self, hand_length_mm: float | None = None) -> None:
        self.hand_length_mm = hand_length_mm
        self.trackers: list[LiveTracker | None] = [None, None]
        self.slots = [Slot(), Slot()]
        self.two_seen = False
        self.size: tuple[int, int] | None = None
        self.seq = 0
        self.started = time.monotonic()

    def close(self) -> None:
        for tracker in self.trackers:
            if tracker is not None:
                tracker.close()

    def _tracker(self, side: str | None = None) -> LiveTracker:
        assert self.size is not None
        return LiveTracker(default_intrinsics(*self.size), self.hand_length_mm, side, detect=False)

    def step(self, m: WireLandmarks) -> Fitted:
        if self.size != (m.width, m.height):  # a new camera: its own intrinsics, a fresh start
            self.close()
            self.size = (m.width, m.height)
            self.trackers = [self._tracker(), None]
            self.slots, self.two_seen = [Slot(), Slot()], False
        now = time.monotonic()
        found = distinct([Detection(m.keypoints_px(h), h.world, h.side, h.score) for h in m.hands()])
        placed: list[Detection | None] = [None, None]
        for s, d in assign(self.slots, found, now, self.two_seen):
            placed[s] = d
        self.two_seen = self.two_seen or len(found) >= 2
        first_tracker = self.trackers[0]
        assert first_tracker is not None
        first = self._hand(first_tracker, placed[0], now, m.capture_us)
        if first.pose is None:
            return Fitted(None)
        if self.trackers[1] is None and placed[1] is not None:
            self.trackers[1] = self._tracker(other_side(first_tracker.fitter.model.side))
        second = _HandStep(None) if self.trackers[1] is None else self._hand(
            self.trackers[1], placed[1], now, m.capture_us)
        pose = wire.encode_pose(dataclasses.replace(first.pose, second=second.pose))
        self.seq += 1
        fitter = first_tracker.fitter
        stream, model = ((stream_info(fitter.model, fitter.art, FPS), model_glb(fitter.model, fitter.shape))
                         if first.new_shape else (None, None))
        other = self.trackers[1].fitter if second.new_shape and self.trackers[1] is not None else None
        return Fitted(pose, stream, model, first.angles,
                      model_glb(other.model, other.shape) if other is not None else None, second.angles)

    def _hand(self, tracker: LiveTracker, d: Detection | None, now: float, capture_us: int) -> _HandStep:
        """One hand's tracker stepped on its detection of the frame (None: not seen)."""
        frame, new_shape = tracker.step_detection(d, now)
        if tracker.art is None:
            return _HandStep(None)
        pose = wire.wire_pose(frame, tracker.art.moving_joints, self.seq, capture_us)
        fitter = tracker.fitter
        at = dataclasses.replace(frame, index=self.seq, time_s=max(0.0, frame.time_s - self.started))
        return _HandStep(pose, angle_frames(fitter.model, fitter.art, fitter.shape, [at])[0], new_shape)
