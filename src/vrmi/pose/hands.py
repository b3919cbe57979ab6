"""Both hands: detecting up to two a frame, and which detections are one hand over time.

MediaPipe's video mode with room for two hands runs its palm search on every frame where it
tracks fewer than two (2.2x the time of room for one on the shared test video, same
landmarks); with room for one, only when the hand is lost. So a video is detected for one
hand, with a still-image search for two every PROBE_S; once it finds two, a two-hand tracker
takes over from the last search that found one (its frames, kept, are detected again) to the
end. A second hand seen for less than PROBE_S between two searches is missed. Still images
are searched for two each. A search (a still image's palm search and landmarks) costs about
twice a tracked frame: on the shared one-hand video the searches every 1 s cost 2 % more CPU
time than room for one alone, every 0.5 s 11 % (3.65 and 3.98 against 3.59 CPU s for 202
frames, decoding included; medians of 3, load 6.5); a one-hand recording's poses are the
same either way. TrackOptions(hands=1) does without them.

The detections are then split into at most two tracks ("slots"): a lone detection belongs
to the first slot until a frame has shown two; after that each goes where it is nearest the
slot's last position (within MAX_GAP_S), its handedness label a tie-breaker. A label that
flips for a frame does not move a detection to the other hand.
"""

from __future__ import annotations

import contextlib
from collections import Counter
from collections.abc import Callable, Sequence

import cv2
import numpy as np

from vrmi.capture import FrameSource
from vrmi.pose.detector import Detection, HandDetector, other_side

PROBE_S = 1.0  # seconds between the searches for a second hand in a video
MAX_GAP_S = 0.5  # a slot last seen longer ago than this is matched by label only
MIN_SECOND = 3  # detections a second hand needs to be kept (fewer: a false find), or all frames
SAME_HAND_IOU = 0.5  # two detections whose boxes overlap this much are one hand
_LABEL_COST = 0.5  # a label against the slot's side, in hand sizes of distance
_UNSEEN_COST = 1.0  # a slot not seen within MAX_GAP_S, in hand sizes

Progress = Callable[[str, int, int | None], None]


def _box(d: Detection) -> np.ndarray:
    return np.concatenate([d.keypoints2d.min(0), d.keypoints2d.max(0)])


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - w * h
    return w * h / union if union > 0 else 0.0


def distinct(hands: Sequence[Detection]) -> list[Detection]:
    """hands without those lying on an earlier one (MediaPipe's first is its best)."""
    kept: list[Detection] = []
    for d in hands:
        if all(_iou(_box(d), _box(k)) < SAME_HAND_IOU for k in kept):
            kept.append(d)
    return kept


def other_side_only(hands: Sequence[Detection]) -> list[Detection]:
    """A still image's hands, a second kept only when MediaPipe calls it the other side: one
    patient's two hands are a left and a right, and a still image has no frames around it to
    confirm a second of the same side (a shared FreiHAND crop of one hand gave two "right")."""
    return list(hands[:1]) + [d for d in hands[1:2] if d.side != hands[0].side]


def detect_hands(source: FrameSource, mirrored: bool, keep_video: bool, hands: int = 2,
                 progress: Progress | None = None
                 ) -> tuple[np.ndarray, list[list[Detection]], list[bytes]]:
    """Every frame's detections (at most `hands`, 1 or 2; the most confident first), their
    times, and the frames as JPEG when keep_video."""
    video = source.fps > 0
    every = max(1, round(PROBE_S * source.fps)) if video else 1
    times: list[float] = []
    found: list[list[Detection]] = []
    jpegs: list[bytes] = []
    with contextlib.ExitStack() as stack:
        one = stack.enter_context(HandDetector(video=video, mirrored=mirrored,
                                               max_hands=1 if video else hands))
        probe = (stack.enter_context(HandDetector(video=False, mirrored=mirrored, max_hands=2))
                 if video and hands == 2 else None)
        two: HandDetector | None = None
        since: list[tuple[int, np.ndarray]] = []  # frames since the last search that found one
        for frame in source:
            k = len(times)
            times.append(frame.time_s)
            if keep_video:
                jpegs.append(cv2.imencode(".jpg", frame.image, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes())
            if two is None and probe is not None and k % every == 0:
                if len(distinct(probe.detect_hands(frame.image))) < 2:
                    since = []
                else:
                    two = stack.enter_context(HandDetector(video=True, mirrored=mirrored, max_hands=2))
                    for j, image in since:
                        found[j] = distinct(two.detect_hands(image))
                    since = []
            if two is not None:
                found.append(distinct(two.detect_hands(frame.image)))
            else:
                hands_here = distinct(one.detect_hands(frame.image))
                found.append(hands_here if video else other_side_only(hands_here))
                if probe is not None:
                    since.append((k, frame.image))
            if progress:
                progress("detect", len(times), source.count)
    return np.array(times), found, jpegs


class Slot:
    """One hand's track as it goes: its labels so far and where it was last seen."""

    def __init__(self) -> None:
        self.labels: Counter[str] = Counter()
        self.last: tuple[float, np.ndarray, float] | None = None  # time, centre, size

    def cost(self, d: Detection, t: float) -> float:
        """How unlike this slot's hand d is, in hand sizes."""
        recent = self.last is not None and t - self.last[0] <= MAX_GAP_S
        cost = (float(np.linalg.norm(d.keypoints2d.mean(0) - self.last[1])) / self.last[2]
                if recent and self.last is not None else _UNSEEN_COST)
        if self.labels and self.labels.most_common(1)[0][0] != d.side:
            cost += _LABEL_COST
        return cost

    def take(self, d: Detection, t: float) -> None:
        self.labels[d.side] += 1
        box = _box(d)
        self.last = (t, d.keypoints2d.mean(0), max(float(np.max(box[2:] - box[:2])), 1.0))


def assign(slots: Sequence[Slot], hands: Sequence[Detection], t: float, two_seen: bool
           ) -> list[tuple[int, Detection]]:
    """One frame's distinct detections (at most two) at time t -> [(slot index, detection)],
    each slot of the two having taken its own. two_seen: whether an earlier frame showed two
    (until then a lone detection is the first slot's). Offline (split_tracks) and live
    (pipeline.remote_fit) alike."""
    if not hands:
        return []
    if len(hands) == 1:
        s = int(two_seen and slots[1].cost(hands[0], t) < slots[0].cost(hands[0], t))
        pairs = [(s, hands[0])]
    else:
        a, b = hands[0], hands[1]
        swap = slots[0].cost(b, t) + slots[1].cost(a, t) < slots[0].cost(a, t) + slots[1].cost(b, t)
        pairs = [(0, b if swap else a), (1, a if swap else b)]
    for s, d in pairs:
        slots[s].take(d, t)
    return pairs


def split_tracks(times: np.ndarray, found: Sequence[Sequence[Detection]]
                 ) -> list[list[Detection | None]]:
    """The detections as one or two hands over time (each a list with one entry a frame,
    None where that hand is not seen), the hand seen most first; [] when none is seen."""
    n = len(found)
    slots = [Slot(), Slot()]
    tracks: list[list[Detection | None]] = [[None] * n, [None] * n]
    two_seen = False
    for i, (t, hands) in enumerate(zip(times, found)):
        for s, d in assign(slots, hands, t, two_seen):
            tracks[s][i] = d
        two_seen = two_seen or len(hands) >= 2
    seen = sorted((k for k in (0, 1) if slots[k].labels), key=lambda k: -sum(slots[k].labels.values()))
    if len(seen) == 2 and sum(slots[seen[1]].labels.values()) < min(MIN_SECOND, n):
        seen = seen[:1]
    return [tracks[k] for k in seen]


def hand_sides(tracks: Sequence[Sequence[Detection | None]]) -> list[str]:
    """Each track's side: the majority of its labels; a second hand labelled as the first
    mostly is the other side (two hands in view are a left and a right)."""
    sides = [Counter(d.side for d in tr if d is not None).most_common(1)[0][0] for tr in tracks]
    if len(sides) == 2 and sides[0] == sides[1]:
        sides[1] = other_side(sides[0])
    return sides
