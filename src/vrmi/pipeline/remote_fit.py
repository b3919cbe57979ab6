"""The live job for a patient whose browser detects the hand: the server fits the hand model
to each frame's landmarks (streaming/landmarks.py) as `vrmi patient` does to its own
detections, and the room gets the stream's hello, the fitted hand's model and a pose frame
per frame, as if the patient had sent them. Causal: the fit of a frame uses only the frames
before it (One Euro smoothing), as the live path does.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

from vrmi.capture.intrinsics import default_intrinsics
from vrmi.measure.angles import angle_frames
from vrmi.pipeline.handmodel import model_glb, stream_info
from vrmi.pipeline.tracker import LiveTracker
from vrmi.pose.detector import Detection
from vrmi.records import AngleFrame
from vrmi.streaming import wire
from vrmi.streaming.landmarks import WireLandmarks

FPS = 30.0  # what a phone's camera sends; the hello's nominal rate


@dataclass(frozen=True)
class Fitted:
    pose: bytes | None  # a wire pose frame; None until the hand's side is known
    stream: dict | None = None  # a new hello, when the hand's model changed
    model: bytes | None = None  # its GLB, with the hello
    # The pose's joint angles (vrmi.measure.angles, as vrmi process stores them): index the
    # pose's sequence number, time_s from the fit's start.
    angles: AngleFrame | None = None


class RemoteFit:
    """One room's fit. hand_length_mm: the patient's, or None for the model's average."""

    def __init__(self, hand_length_mm: float | None = None) -> None:
        self.hand_length_mm = hand_length_mm
        self.tracker: LiveTracker | None = None
        self.size: tuple[int, int] | None = None
        self.seq = 0
        self.started = time.monotonic()

    def close(self) -> None:
        if self.tracker is not None:
            self.tracker.close()

    def step(self, m: WireLandmarks) -> Fitted:
        if self.size != (m.width, m.height):  # a new camera: its own intrinsics, a fresh start
            self.close()
            self.size = (m.width, m.height)
            self.tracker = LiveTracker(default_intrinsics(m.width, m.height), self.hand_length_mm,
                                       detect=False)
        tracker = self.tracker
        assert tracker is not None
        d = Detection(m.keypoints_px(), m.world, m.side, m.score) if m.found else None
        frame, new_shape = tracker.step_detection(d, time.monotonic())
        if tracker.art is None:
            return Fitted(None)
        pose = wire.encode_pose(wire.wire_pose(frame, tracker.art.moving_joints, self.seq, m.capture_us))
        fitter = tracker.fitter
        at = dataclasses.replace(frame, index=self.seq, time_s=max(0.0, frame.time_s - self.started))
        angles = angle_frames(fitter.model, fitter.art, fitter.shape, [at])[0]
        self.seq += 1
        if not new_shape:
            return Fitted(pose, angles=angles)
        return Fitted(pose, stream_info(fitter.model, fitter.art, FPS), model_glb(fitter.model, fitter.shape),
                      angles)
