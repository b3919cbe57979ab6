"""From frames to fitted, personalised hands: detect, choose side and shape, fit, smooth.

An offline recording runs in two passes: MediaPipe over every frame, then
the shape over key frames and the pose of every frame. The second pass is
cheap (the skeleton only), so the whole pipeline costs little more than the
detector alone.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from vrmi.capture import FrameSource, default_intrinsics
from vrmi.errors import VrmiError
from vrmi.hand import HandModel, HandShape, load_hand_model
from vrmi.hand.articulation import Articulation
from vrmi.pose.detector import Detection
from vrmi.pose.fit import FitWeights, fit_shape, make_fitter
from vrmi.pose.hands import detect_hands, hand_sides, split_tracks
from vrmi.pose.smoothing import OneEuroSettings
from vrmi.pose.temporal import TemporalWeights, fit_sequence
from vrmi.pose.tracking import FrameTracker
from vrmi.records import Intrinsics, PoseFrame, SessionHeader

KEY_FRAMES = 8


@dataclass
class TrackOptions:
    hand_length_mm: float | None = None  # the patient's wrist-to-middle-tip length
    intrinsics: Intrinsics | None = None  # else the default field of view
    mano_path: str | None = None  # the user's own MANO model instead of Anny
    mirrored: bool = False  # selfie-mirrored input
    smoothing: OneEuroSettings | None = field(default_factory=OneEuroSettings)
    keep_video: bool = False  # keep JPEG frames to store with the session
    weights: FitWeights = field(default_factory=FitWeights)
    # The whole recording's poses fitted jointly over time (pose/temporal.py); None: per frame.
    temporal: TemporalWeights | None = field(default_factory=TemporalWeights)
    hands: int = 2  # the most hands tracked, 1 or 2 (1: no search for a second)


@dataclass
class Track:
    """Everything a session needs, plus the figures for the report."""

    header: SessionHeader
    frames: list[PoseFrame]
    model: HandModel
    articulation: Articulation
    shape: HandShape
    params: np.ndarray  # (N, 28) fitted parameters, NaN where lost
    reprojection_px: np.ndarray  # (N,) mean over keypoints vs detections, NaN where lost
    seconds: float  # wall time of the whole pipeline
    seconds_detect: float
    video_jpegs: list[bytes]  # the first hand's track holds them
    second: Track | None = None  # the other hand, when two are seen (pose/hands.py)

    @property
    def fps(self) -> float:
        return len(self.frames) / self.seconds if self.seconds else 0.0


def _key_frames(detections: list[Detection | None], count: int) -> list[int]:
    """The most confident detections, spread over the recording."""
    found = [i for i, d in enumerate(detections) if d is not None]
    if len(found) <= count:
        return found
    bins = np.array_split(np.array(found), count)
    return [int(b[np.argmax([detections[i].score for i in b])]) for b in bins]


def _joint_fit(fitter, times: np.ndarray, detections: list[Detection | None], params: np.ndarray,
               weights: TemporalWeights) -> tuple[np.ndarray, np.ndarray]:
    """The per-frame fits (their start) refined jointly over time on the raw detections: the
    One Euro filter's lag is not carried into the poses. -> (params, filled)."""
    kp2d = np.full((len(detections), 21, 2), np.nan)
    world = np.full((len(detections), 21, 3), np.nan)
    for i, d in enumerate(detections):
        if d is not None:
            kp2d[i], world[i] = d.keypoints2d, d.world
    fit = fit_sequence(fitter, times, kp2d, world, params, weights)
    return fit.params, fit.filled


def track(source: FrameSource, options: TrackOptions = TrackOptions(),
          progress: Callable[[str, int, int | None], None] | None = None) -> Track:
    """Run the whole pose pipeline over one source: each hand seen (up to options.hands)
    its own track, shape and fit over time (pose/hands.py); the hand seen most is the one
    returned, the other its `second`.

    Raises VrmiError when no frame shows a hand.
    """
    if options.hands not in (1, 2):
        raise VrmiError(f"hands: {options.hands} (1 or 2 hands to track)")
    start = time.perf_counter()
    times, found, jpegs = detect_hands(source, options.mirrored, options.keep_video,
                                       options.hands, progress)
    seconds_detect = time.perf_counter() - start
    hands = split_tracks(times, found)
    if not hands:
        raise VrmiError(f"{source.name}: no hand found in any of its {len(found)} frames")
    tracks = [_fit_hand(source, times, detections, side, options, progress)
              for detections, side in zip(hands, hand_sides(hands))]
    seconds = time.perf_counter() - start
    second = (dataclasses.replace(tracks[1], seconds=seconds, seconds_detect=seconds_detect)
              if len(tracks) == 2 else None)
    return dataclasses.replace(tracks[0], seconds=seconds, seconds_detect=seconds_detect,
                               video_jpegs=jpegs, second=second)


def _fit_hand(source: FrameSource, times: np.ndarray, detections: list[Detection | None],
              side: str, options: TrackOptions,
              progress: Callable[[str, int, int | None], None] | None) -> Track:
    """One hand's track over the recording: its shape, per-frame fits, the fit over time."""
    model = load_hand_model(side, options.mano_path)
    intr = options.intrinsics or default_intrinsics(source.width, source.height)
    length, scale_source = model.scale_for(options.hand_length_mm)
    fitter = make_fitter(model, intr.K, length, weights=options.weights)
    keys = _key_frames(detections, KEY_FRAMES)
    shape, _ = fit_shape(fitter, [(d.keypoints2d, d.world) for i in keys
                                  if (d := detections[i]) is not None], length)

    n = len(detections)
    params = np.full((n, 28), np.nan)
    reproj = np.full(n, np.nan)
    tracker = FrameTracker(fitter, options.smoothing)
    for i, (t, d) in enumerate(zip(times, detections)):
        if d is None:
            # Lost: marked; the joint fit fills short gaps from the motion prior and marks
            # them filled. (A detection whose handedness label flips for a frame is kept:
            # the side is the track's.)
            tracker.lost()
            continue
        params[i] = tracker.step(d, t)
        reproj[i] = fitter.reprojection_px(params[i], d.keypoints2d).mean()
        if progress:
            progress("fit", i + 1, n)
    filled = np.zeros(n, dtype=bool)
    if options.temporal is not None:
        params, filled = _joint_fit(fitter, times, detections, params, options.temporal)
        reproj = np.array([fitter.reprojection_px(p, d.keypoints2d).mean() if d is not None
                           and not np.isnan(p[0]) else np.nan for p, d in zip(params, detections)])
    tracked = ~np.isnan(params[:, 0])
    quats = np.zeros((n, model.num_joints, 4))
    quats[tracked] = fitter.art.quats(params[tracked])  # one batched conversion
    frames = [PoseFrame(i, float(t), False, 0.0) if not tracked[i] else
              PoseFrame(i, float(t), True, 0.0, quats[i], params[i, 3:6].copy(), filled=True)
              if filled[i] or d is None else
              PoseFrame(i, float(t), True, d.score, quats[i], params[i, 3:6].copy(), d.keypoints2d)
              for i, (t, d) in enumerate(zip(times, detections))]
    header = SessionHeader(
        hand_model=model.name, side=side, betas=shape.betas, scale=shape.scale,
        scale_source=scale_source, joint_names=model.joint_names, parents=model.parents,
        intrinsics=intr, source_fps=source.fps,
    )
    return Track(header, frames, model, fitter.art, shape, params, reproj, 0.0, 0.0, [])
