"""vrmi's binary wire format for pose frames (version 1). See docs/protocol.md.

A pose frame, little-endian:

    offset size  field
    0      1     version (1)
    1      1     message type (1 = pose)
    2      1     flags: bit 0 tracked
    3      1     confidence, 0-255
    4      4     sequence number, uint32
    8      8     capture time, int64 microseconds (sender's clock)
    16     6     wrist translation, 3 x int16, 0.1 mm (+-3.27 m)
    22     1     n, the number of joint rotations that follow
    23     4n    rotations, smallest-three: 2 bits index of the largest component,
                 then the other three, 10 bits each over [-1/sqrt2, 1/sqrt2]

Only joints that can move are sent (the stream's header names them), so a
MANO-like hand of 16 moving joints costs 87 bytes per frame.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

VERSION = 1
POSE = 1
_HEAD = struct.Struct("<BBBBIq3hB")
_BITS = 10
_LEVELS = (1 << _BITS) - 1
_RANGE = 1 / np.sqrt(2)


class WireError(ValueError):
    """A malformed, truncated or unsupported frame."""


@dataclass(frozen=True)
class WirePose:
    seq: int
    capture_us: int
    tracked: bool
    confidence: float
    translation: np.ndarray  # (3,) metres
    quats: np.ndarray  # (n, 4) x, y, z, w, for the stream's moving joints


def pack_quats(quats: np.ndarray) -> np.ndarray:
    """(n, 4) unit quaternions -> (n,) uint32 smallest-three codes."""
    q = quats / np.linalg.norm(quats, axis=1, keepdims=True)
    largest = np.argmax(np.abs(q), axis=1)
    q = q * np.sign(q[np.arange(len(q)), largest])[:, None]  # q and -q are one rotation
    rest = np.array([np.delete(row, i) for row, i in zip(q, largest)]).reshape(len(q), 3)
    levels = np.round((np.clip(rest, -_RANGE, _RANGE) + _RANGE) / (2 * _RANGE) * _LEVELS)
    levels = levels.astype(np.uint32)
    return (largest.astype(np.uint32) << 30) | (levels[:, 0] << 20) | (levels[:, 1] << 10) | levels[:, 2]


def unpack_quats(codes: np.ndarray) -> np.ndarray:
    """(n,) uint32 -> (n, 4) unit quaternions."""
    codes = codes.astype(np.uint32)
    largest = (codes >> 30).astype(int)
    rest = np.stack([(codes >> s) & _LEVELS for s in (20, 10, 0)], axis=1)
    rest = rest.astype(float) / _LEVELS * (2 * _RANGE) - _RANGE
    big = np.sqrt(np.clip(1 - (rest**2).sum(axis=1), 0, 1))
    out = np.empty((len(codes), 4))
    for k, (i, r, b) in enumerate(zip(largest, rest, big)):
        out[k] = np.insert(r, i, b)
    return out


def encode_pose(p: WirePose) -> bytes:
    t = np.clip(np.round(np.asarray(p.translation) * 1e4), -32768, 32767).astype(int)
    n = len(p.quats)
    if n > 255:
        raise WireError(f"pose frame: {n} joints, at most 255")
    head = _HEAD.pack(VERSION, POSE, int(bool(p.tracked)), int(round(np.clip(p.confidence, 0, 1) * 255)),
                      p.seq & 0xFFFFFFFF, int(p.capture_us), *t.tolist(), n)
    return head + pack_quats(p.quats).astype("<u4").tobytes() if n else head


def decode_pose(data: bytes) -> WirePose:
    if len(data) < _HEAD.size:
        raise WireError(f"pose frame: truncated ({len(data)} bytes, header needs {_HEAD.size})")
    version, kind, flags, conf, seq, capture_us, tx, ty, tz, n = _HEAD.unpack_from(data)
    if version != VERSION:
        raise WireError(f"pose frame: unsupported version {version} (this side speaks {VERSION})")
    if kind != POSE:
        raise WireError(f"pose frame: message type {kind} is not a pose")
    if len(data) != _HEAD.size + 4 * n:
        raise WireError(f"pose frame: {len(data)} bytes, {_HEAD.size + 4 * n} expected for {n} joints")
    codes = np.frombuffer(data, dtype="<u4", offset=_HEAD.size, count=n)
    return WirePose(seq, capture_us, bool(flags & 1), conf / 255, np.array([tx, ty, tz]) / 1e4,
                    unpack_quats(codes) if n else np.zeros((0, 4)))
