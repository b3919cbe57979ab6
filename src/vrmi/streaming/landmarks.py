"""The landmarks message (wire type 4): a browser's hand detection, sent instead of a pose
when the patient's page detects the hand itself and the server fits the hand model.

Little-endian:

    offset size   field
    0      1      version (1)
    1      1      message type (4 = landmarks)
    2      1      flags: bit 0 a hand was found, bit 1 a second hand follows (with bit 0 only)
    3      1      the detection's score, 0-255
    4      4      sequence number, uint32
    8      8      capture time, int64 microseconds (the sender's clock, synced by pings)
    16     2      image width, pixels, uint16
    18     2      image height, pixels, uint16
    20     1      side: 0 right, 1 left (of the unmirrored camera image)
    21     3      zero
    24     168    21 image landmarks, x and y float32, fractions of the width and height
    192    252    21 world landmarks, x, y, z float32, metres, hand-centred (MediaPipe's)

444 bytes with a hand, 24 without. With flag bit 1, a second hand of the same frame follows
(MediaPipe's other one, when both hands are in view): its score (1 byte, 0-255), side (1),
2 zero bytes, then its 21 image and 21 world landmarks as above: 424 bytes more, 868 in all.
Which is first says nothing (the detector's order); the server tells the hands apart by
continuity and side (pose/hands.py). The relay answers nothing; the server's fit turns each
into a pose frame of the room (docs/protocol.md).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from vrmi.streaming.errors import WireError
from vrmi.streaming.wire import LANDMARKS, VERSION

_HEAD = struct.Struct("<BBBBIqHHB3x")
_POINTS = 21 * 2 * 4 + 21 * 3 * 4
FOUND_SIZE = _HEAD.size + _POINTS
_SECOND = struct.Struct("<BB2x")  # the second hand's score and side
TWO_SIZE = FOUND_SIZE + _SECOND.size + _POINTS
MAX_SIDE = 8192  # pixels: no camera a page runs sends a larger frame
SIDES = ("right", "left")


@dataclass(frozen=True)
class HandLandmarks:
    """One more hand of a frame: as WireLandmarks holds its first."""

    score: float
    side: str
    image: np.ndarray  # (21, 2) fractions of the image
    world: np.ndarray  # (21, 3) metres


@dataclass(frozen=True)
class WireLandmarks:
    seq: int
    capture_us: int
    found: bool
    score: float
    width: int
    height: int
    side: str
    image: np.ndarray  # (21, 2) fractions of the image; (0, 2) when not found
    world: np.ndarray  # (21, 3) metres; (0, 3) when not found
    second: HandLandmarks | None = None  # the frame's other hand, when both are in view

    def hands(self) -> list[HandLandmarks]:
        """The frame's hands (none, one or two), in the sender's order."""
        first = [HandLandmarks(self.score, self.side, self.image, self.world)] if self.found else []
        return first + ([self.second] if self.second is not None else [])

    def keypoints_px(self, hand: HandLandmarks | None = None) -> np.ndarray:
        """(21, 2) pixels of hand (the first when None), as the pose stage's detections hold them."""
        image = self.image if hand is None else hand.image
        return image * np.array([self.width, self.height], dtype=float)


def _points(m: HandLandmarks | WireLandmarks) -> bytes:
    return np.asarray(m.image, "<f4").tobytes() + np.asarray(m.world, "<f4").tobytes()


def _score(score: float) -> int:
    return int(round(np.clip(score, 0, 1) * 255))


def encode_landmarks(m: WireLandmarks) -> bytes:
    if m.second is not None and not m.found:
        raise WireError("landmarks: a second hand needs a first")
    flags = int(m.found) | (2 if m.second is not None else 0)
    head = _HEAD.pack(VERSION, LANDMARKS, flags, _score(m.score), m.seq & 0xFFFFFFFF,
                      int(m.capture_us), m.width, m.height, SIDES.index(m.side))
    if not m.found:
        return head
    out = head + _points(m)
    if m.second is None:
        return out
    return out + _SECOND.pack(_score(m.second.score), SIDES.index(m.second.side)) + _points(m.second)


def _read_points(data: bytes, at: int) -> tuple[np.ndarray, np.ndarray]:
    image = np.frombuffer(data, "<f4", 42, at).reshape(21, 2).astype(float)
    world = np.frombuffer(data, "<f4", 63, at + 168).reshape(21, 3).astype(float)
    # NaN or a point far off the image cannot come from a detector: refused, not fitted.
    if not (np.isfinite(image).all() and np.isfinite(world).all()
            and np.abs(image).max() <= 4 and np.abs(world).max() <= 1):
        raise WireError("landmarks: values out of range")
    return image, world


def decode_landmarks(data: bytes) -> WireLandmarks:
    if len(data) < _HEAD.size:
        raise WireError(f"landmarks: truncated ({len(data)} bytes, header needs {_HEAD.size})")
    _, kind, flags, score, seq, capture_us, width, height, side = _HEAD.unpack_from(data)
    if kind != LANDMARKS:
        raise WireError(f"landmarks: message type {kind} is not landmarks")
    found, two = bool(flags & 1), bool(flags & 2)
    if two and not found:
        raise WireError("landmarks: a second hand without a first")
    size = TWO_SIZE if two else FOUND_SIZE if found else _HEAD.size
    if len(data) != size:
        raise WireError(f"landmarks: {len(data)} bytes, {size} expected")
    if not (0 < width <= MAX_SIDE and 0 < height <= MAX_SIDE) or side >= len(SIDES):
        raise WireError(f"landmarks: image {width}x{height}, side {side}: out of range")
    image, world = np.zeros((0, 2)), np.zeros((0, 3))
    if found:
        image, world = _read_points(data, _HEAD.size)
    second = None
    if two:
        score2, side2 = _SECOND.unpack_from(data, FOUND_SIZE)
        if side2 >= len(SIDES):
            raise WireError(f"landmarks: second hand's side {side2}: out of range")
        second = HandLandmarks(score2 / 255, SIDES[side2], *_read_points(data, FOUND_SIZE + _SECOND.size))
    return WireLandmarks(seq, capture_us, found, score / 255, width, height, SIDES[side], image, world,
                         second)


class LandmarkFitter(Protocol):
    """Fits the hand model to a room's landmarks (the clinic's server): what it makes of
    them comes back through the room's server_hello, server_blob and server_pose."""

    def landmarks(self, room_id: str, m: WireLandmarks) -> None: ...
