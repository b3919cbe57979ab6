"""The landmarks message (wire type 4): a browser's hand detection, sent instead of a pose
when the patient's page detects the hand itself and the server fits the hand model.

Little-endian:

    offset size   field
    0      1      version (1)
    1      1      message type (4 = landmarks)
    2      1      flags: bit 0 a hand was found
    3      1      the detection's score, 0-255
    4      4      sequence number, uint32
    8      8      capture time, int64 microseconds (the sender's clock, synced by pings)
    16     2      image width, pixels, uint16
    18     2      image height, pixels, uint16
    20     1      side: 0 right, 1 left (of the unmirrored camera image)
    21     3      zero
    24     168    21 image landmarks, x and y float32, fractions of the width and height
    192    252    21 world landmarks, x, y, z float32, metres, hand-centred (MediaPipe's)

444 bytes with a hand, 24 without. The relay answers nothing; the server's fit turns each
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
FOUND_SIZE = _HEAD.size + 21 * 2 * 4 + 21 * 3 * 4
MAX_SIDE = 8192  # pixels: no camera a page runs sends a larger frame
SIDES = ("right", "left")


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

    def keypoints_px(self) -> np.ndarray:
        """(21, 2) pixels, as the pose stage's detections hold them."""
        return self.image * np.array([self.width, self.height], dtype=float)


def encode_landmarks(m: WireLandmarks) -> bytes:
    head = _HEAD.pack(VERSION, LANDMARKS, int(m.found), int(round(np.clip(m.score, 0, 1) * 255)),
                      m.seq & 0xFFFFFFFF, int(m.capture_us), m.width, m.height, SIDES.index(m.side))
    if not m.found:
        return head
    return head + np.asarray(m.image, "<f4").tobytes() + np.asarray(m.world, "<f4").tobytes()


def decode_landmarks(data: bytes) -> WireLandmarks:
    if len(data) < _HEAD.size:
        raise WireError(f"landmarks: truncated ({len(data)} bytes, header needs {_HEAD.size})")
    _, kind, flags, score, seq, capture_us, width, height, side = _HEAD.unpack_from(data)
    if kind != LANDMARKS:
        raise WireError(f"landmarks: message type {kind} is not landmarks")
    found = bool(flags & 1)
    if len(data) != (FOUND_SIZE if found else _HEAD.size):
        raise WireError(f"landmarks: {len(data)} bytes, {FOUND_SIZE if found else _HEAD.size} expected")
    if not (0 < width <= MAX_SIDE and 0 < height <= MAX_SIDE) or side >= len(SIDES):
        raise WireError(f"landmarks: image {width}x{height}, side {side}: out of range")
    image, world = np.zeros((0, 2)), np.zeros((0, 3))
    if found:
        image = np.frombuffer(data, "<f4", 42, _HEAD.size).reshape(21, 2).astype(float)
        world = np.frombuffer(data, "<f4", 63, _HEAD.size + 168).reshape(21, 3).astype(float)
        # NaN or a point far off the image cannot come from a detector: refused, not fitted.
        if not (np.isfinite(image).all() and np.isfinite(world).all()
                and np.abs(image).max() <= 4 and np.abs(world).max() <= 1):
            raise WireError("landmarks: values out of range")
    return WireLandmarks(seq, capture_us, found, score / 255, width, height, SIDES[side], image, world)


class LandmarkFitter(Protocol):
    """Fits the hand model to a room's landmarks (the clinic's server): what it makes of
    them comes back through the room's server_hello, server_blob and server_pose."""

    def landmarks(self, room_id: str, m: WireLandmarks) -> None: ...
