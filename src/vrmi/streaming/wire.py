"""vrmi's binary wire format (version 1), as docs/protocol.md specifies it.

Every message starts with a version byte and a type byte: 1 pose frame,
2 blob chunk, 3 control message (JSON), 4 landmarks (streaming/landmarks.py). web/wire.js
mirrors this module.

A pose frame, little-endian:

    offset size  field
    0      1     version (1)
    1      1     message type (1 = pose)
    2      1     flags: bit 0 tracked, bit 1 a second hand follows
    3      1     confidence, 0-255
    4      4     sequence number, uint32
    8      8     capture time, int64 microseconds (sender's clock)
    16     6     wrist translation, 3 x int16, 0.1 mm (+-3.27 m)
    22     1     n, the number of joint rotations that follow
    23     4n    rotations, smallest-three: 2 bits index of the largest component,
                 then the other three, 10 bits each over [-1/sqrt2, 1/sqrt2]

With flag bit 1, the second hand of the same camera frame follows (live, when both hands
are in view; its model the room's second_model): flags (bit 0 tracked), confidence,
translation (3 x int16), n, and its n rotations as above: 9 + 4n bytes. A one-hand frame is
as it always was.

Only joints that can move are sent (the stream's header names them), so a
MANO-like hand of 16 moving joints costs 87 bytes per frame. The 10-bit
components keep the angular error under 0.25 degree (0.226 measured over
200 000 random rotations; see quaternion_error_deg).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from vrmi.limits import load_json
from vrmi.records import PoseFrame
from vrmi.streaming.errors import WireError
from vrmi.streaming.limits import CHUNK_SIZE as CHUNK_SIZE
from vrmi.streaming.limits import MAX_BLOB as MAX_BLOB
from vrmi.streaming.limits import MAX_CONTROL as MAX_CONTROL
from vrmi.streaming.limits import MAX_MESSAGE as MAX_MESSAGE
from vrmi.streaming.limits import MAX_POSE_JOINTS

VERSION = 1
POSE = 1
_HEAD = struct.Struct("<BBBBIq3hB")
_SECOND = struct.Struct("<BB3hB")  # the second hand's part: flags, confidence, translation, n
_BITS = 10
_LEVELS = (1 << _BITS) - 1
_RANGE = 1 / np.sqrt(2)


@dataclass(frozen=True)
class WirePose:
    seq: int
    capture_us: int
    tracked: bool
    confidence: float
    translation: np.ndarray  # (3,) metres
    quats: np.ndarray  # (n, 4) x, y, z, w, for the stream's moving joints
    # The second hand of the same camera frame (its seq and capture_us are this one's), or None.
    second: WirePose | None = None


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
    # No encoder makes three past the unit sphere (the largest is at least 1/2): such a code
    # is scaled back onto it, as the page does (wire.js unpackQuat), to stay a rotation.
    s = (rest**2).sum(axis=1)
    rest = rest / np.sqrt(np.maximum(s, 1))[:, None]
    big = np.sqrt(np.clip(1 - s, 0, 1))
    out = np.empty((len(codes), 4))
    for k, (i, r, b) in enumerate(zip(largest, rest, big)):
        out[k] = np.insert(r, i, b)
    return out


def _hand_part(p: WirePose) -> tuple[list[int], bytes]:
    """A hand's confidence, translation (0.1 mm) and rotation count, and its rotations."""
    t = np.clip(np.round(np.asarray(p.translation) * 1e4), -32768, 32767).astype(int)
    n = len(p.quats)
    if n > MAX_POSE_JOINTS:
        raise WireError(f"pose frame: {n} joints, at most {MAX_POSE_JOINTS}")
    codes = pack_quats(p.quats).astype("<u4").tobytes() if n else b""
    return [int(round(np.clip(p.confidence, 0, 1) * 255)), *t.tolist(), n], codes


def encode_pose(p: WirePose) -> bytes:
    (conf, *rest), codes = _hand_part(p)
    flags = int(bool(p.tracked)) | (2 if p.second is not None else 0)
    out = _HEAD.pack(VERSION, POSE, flags, conf, p.seq & 0xFFFFFFFF, int(p.capture_us), *rest) + codes
    if p.second is None:
        return out
    part, codes = _hand_part(p.second)
    return out + _SECOND.pack(int(bool(p.second.tracked)), *part) + codes


def decode_pose(data: bytes) -> WirePose:
    if len(data) < _HEAD.size:
        raise WireError(f"pose frame: truncated ({len(data)} bytes, header needs {_HEAD.size})")
    version, kind, flags, conf, seq, capture_us, tx, ty, tz, n = _HEAD.unpack_from(data)
    if version != VERSION:
        raise WireError(f"pose frame: unsupported version {version} (this side speaks {VERSION})")
    if kind != POSE:
        raise WireError(f"pose frame: message type {kind} is not a pose")
    end = _HEAD.size + 4 * n
    if flags & 2 and len(data) < end + _SECOND.size:
        raise WireError(f"pose frame: {len(data)} bytes, too few for a second hand after {n} joints")
    n2 = _SECOND.unpack_from(data, end)[-1] if flags & 2 else 0
    size = end + (_SECOND.size + 4 * n2 if flags & 2 else 0)
    if len(data) != size:
        raise WireError(f"pose frame: {len(data)} bytes, {size} expected for {n} joints"
                        + (f" and a second hand's {n2}" if flags & 2 else ""))
    second = None
    if flags & 2:
        f2, c2, x2, y2, z2, _ = _SECOND.unpack_from(data, end)
        second = WirePose(seq, capture_us, bool(f2 & 1), c2 / 255, np.array([x2, y2, z2]) / 1e4,
                          _rotations(data, end + _SECOND.size, n2))
    return WirePose(seq, capture_us, bool(flags & 1), conf / 255, np.array([tx, ty, tz]) / 1e4,
                    _rotations(data, _HEAD.size, n), second)


def _rotations(data: bytes, offset: int, n: int) -> np.ndarray:
    codes = np.frombuffer(data, dtype="<u4", offset=offset, count=n)
    return unpack_quats(codes) if n else np.zeros((0, 4))


# --- Everything else on the wire: blob chunks and control messages -----------------

CHUNK = 2
CONTROL = 3
LANDMARKS = 4  # a browser's detection, for the server to fit (streaming/landmarks.py)
BLOB_KINDS = {"model": 1, "texture": 2, "recording": 3, "meshes": 4, "keyframes": 5,
              "second_model": 6, "second_recording": 7}
_BLOB_NAMES = {v: k for k, v in BLOB_KINDS.items()}
_CHUNK_HEAD = struct.Struct("<BBBBIII32s32s")
_LEN = struct.Struct("<I")


@dataclass(frozen=True)
class Chunk:
    """One piece of a blob. digest: SHA-256 of the whole blob, which names it."""

    blob: str  # a BLOB_KINDS name
    index: int
    count: int
    size: int  # of the whole blob
    digest: bytes
    data: bytes


def chunk_count(size: int) -> int:
    return max(1, -(-size // CHUNK_SIZE))


def split_blob(blob: str, data: bytes) -> list[bytes]:
    """A blob as encoded chunk messages, each carrying its own SHA-256."""
    import hashlib

    if blob not in BLOB_KINDS:
        raise WireError(f"blob: unknown kind {blob!r}")
    if len(data) > MAX_BLOB:
        raise WireError(f"blob: {len(data)} bytes, at most {MAX_BLOB}")
    digest = hashlib.sha256(data).digest()
    n = chunk_count(len(data))
    out = []
    for i in range(n):
        part = data[i * CHUNK_SIZE:(i + 1) * CHUNK_SIZE]
        out.append(_CHUNK_HEAD.pack(VERSION, CHUNK, BLOB_KINDS[blob], 0, i, n, len(data), digest,
                                    hashlib.sha256(part).digest()) + part)
    return out


def decode_chunk(data: bytes) -> Chunk:
    """Raises WireError when malformed, or when the data does not match its hash."""
    import hashlib

    _check_head(data, CHUNK, _CHUNK_HEAD.size, "chunk")
    _, _, kind, _, index, count, size, digest, part_hash = _CHUNK_HEAD.unpack_from(data)
    part = bytes(data[_CHUNK_HEAD.size:])
    if kind not in _BLOB_NAMES:
        raise WireError(f"chunk: unknown blob kind {kind}")
    if size > MAX_BLOB or count != chunk_count(size) or index >= count:
        raise WireError(f"chunk: {index}/{count} of a {size}-byte blob is not a valid piece")
    expected = min(CHUNK_SIZE, size - index * CHUNK_SIZE)
    if len(part) != expected:
        raise WireError(f"chunk: {len(part)} data bytes, {expected} expected")
    if hashlib.sha256(part).digest() != part_hash:
        raise WireError("chunk: data does not match its SHA-256")
    return Chunk(_BLOB_NAMES[kind], index, count, size, digest, part)


def encode_control(message: dict) -> bytes:
    """A control message: a JSON object with a "kind", after the two-byte head."""
    import json

    body = json.dumps(message, separators=(",", ":"), allow_nan=False).encode()
    if len(body) + 2 > MAX_CONTROL:
        raise WireError(f"control: {len(body)} bytes, at most {MAX_CONTROL - 2}")
    parse_json(body, "control")  # the writer refuses what the reader would (64-bit integers)
    return bytes([VERSION, CONTROL]) + body


def parse_json(data: bytes, what: str, max_bytes: int = MAX_MESSAGE) -> Any:
    """UTF-8 JSON from outside -> its value; WireError naming `what` and the cause for anything
    else: the same bounds as every file reader (vrmi.limits.load_json: depth, values, NaN and
    infinity, integers beyond 64 bits)."""
    try:
        return load_json(bytes(data).decode("utf-8"), max_bytes)
    except UnicodeDecodeError:
        raise WireError(f"{what}: not UTF-8") from None
    except ValueError as e:
        raise WireError(f"{what}: not JSON within the limits ({e})") from None


def decode_control(data: bytes) -> dict:
    _check_head(data, CONTROL, 2, "control")
    if len(data) > MAX_CONTROL:
        raise WireError(f"control: {len(data)} bytes, at most {MAX_CONTROL}")
    message = parse_json(data[2:], "control")
    if not isinstance(message, dict) or not isinstance(message.get("kind"), str):
        raise WireError("control: not an object with a string 'kind'")
    return message


def message_type(data: bytes) -> int:
    """The type of any message, after checking its version; WireError if neither is known."""
    if len(data) < 2:
        raise WireError(f"message: truncated ({len(data)} bytes)")
    if len(data) > MAX_MESSAGE:
        raise WireError(f"message: {len(data)} bytes, at most {MAX_MESSAGE}")
    if data[0] != VERSION:
        raise WireError(f"message: unsupported version {data[0]} (this side speaks {VERSION})")
    if data[1] not in (POSE, CHUNK, CONTROL, LANDMARKS):
        raise WireError(f"message: unknown type {data[1]}")
    return data[1]


def _check_head(data: bytes, kind: int, size: int, what: str) -> None:
    if len(data) < size:
        raise WireError(f"{what}: truncated ({len(data)} bytes, header needs {size})")
    if data[0] != VERSION:
        raise WireError(f"{what}: unsupported version {data[0]} (this side speaks {VERSION})")
    if data[1] != kind:
        raise WireError(f"{what}: message type {data[1]} is not a {what}")


_TIMED_HEAD = struct.Struct("<qI")


def pack_timed(blob: str, items: list[tuple[int, bytes]], head: bytes = b"") -> bytes:
    """A blob of timed items ("meshes": a reconstruction's Draco meshes; "keyframes": the
    texture's per-key-frame partials, WebP, see pack_keyframes): after head, per item its
    capture time (int64 µs from the session's start), its length (uint32) and its bytes,
    items back to back."""
    out = bytearray(head)
    for capture_us, data in items:
        out += _TIMED_HEAD.pack(int(capture_us), len(data)) + data
    if len(out) > MAX_BLOB:
        raise WireError(f"{blob}: {len(out)} bytes, a blob may hold at most {MAX_BLOB}")
    return bytes(out)


def pack_keyframes(recording: bytes, items: list[tuple[int, bytes]]) -> bytes:
    """The "keyframes" blob: the SHA-256 of the recording blob these key frames are of, then
    the partials as pack_timed lays them out. The page shows them only over that recording, so
    an upload stopped halfway (a refusal, a lost connection) never puts one recording's skin on
    another."""
    import hashlib

    return pack_timed("keyframes", items, hashlib.sha256(recording).digest())


def pack_second_recording(recording: bytes, second: bytes) -> bytes:
    """The "second_recording" blob: the SHA-256 of the recording blob (the first hand's) it goes
    with, then the second hand's frames as a recording blob holds them. The page shows the
    second hand only beside that recording, as it does key frames."""
    import hashlib

    if 32 + len(second) > MAX_BLOB:
        raise WireError(f"second_recording: {32 + len(second)} bytes, at most {MAX_BLOB}")
    return hashlib.sha256(recording).digest() + second


def frame_stream(message: bytes) -> bytes:
    """Length-prefix a message for a byte stream (QUIC streams; a recording's poses)."""
    return _LEN.pack(len(message)) + message


class StreamDecoder:
    """Splits a byte stream of length-prefixed messages; WireError on an oversized length."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[bytes]:
        self._buf += data
        out = []
        while len(self._buf) >= _LEN.size:
            (n,) = _LEN.unpack_from(self._buf)
            if n > MAX_MESSAGE:
                raise WireError(f"stream: a {n}-byte message, at most {MAX_MESSAGE}")
            if len(self._buf) < _LEN.size + n:
                break
            out.append(bytes(self._buf[_LEN.size:_LEN.size + n]))
            del self._buf[:_LEN.size + n]
        return out


def quaternion_error_deg(quats: np.ndarray) -> np.ndarray:
    """(n, 4) unit quaternions -> (n,) angle in degrees between each and its round trip."""
    q = quats / np.linalg.norm(quats, axis=1, keepdims=True)
    back = unpack_quats(pack_quats(q))
    dot = np.clip(np.abs((q * back).sum(axis=1)), 0, 1)
    return np.degrees(2 * np.arccos(dot))


def wire_pose(frame: PoseFrame, moving: np.ndarray, seq: int, capture_us: int) -> WirePose:
    """A fitted frame as the stream sends it: the rotations of the moving joints (indices
    into the frame's (J, 4) quats); a lost hand goes too, with no rotations and a zero
    translation, so the doctor sees it is lost. A second hand is added with
    dataclasses.replace(pose, second=...)."""
    if frame.quats is None or frame.translation is None:  # not tracked
        return WirePose(seq, capture_us, False, frame.confidence, np.zeros(3), np.zeros((0, 4)))
    return WirePose(seq, capture_us, True, frame.confidence, frame.translation, frame.quats[moving])
