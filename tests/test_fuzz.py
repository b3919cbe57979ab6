"""The short fuzz run (every target over its corpus, its reproducers and seeded mutations) and
the encode-then-decode properties of the wire format and the session records (hypothesis).

The long run is bench/fuzz.py; the targets and their contract are tests/fuzz/.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import random
import struct
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fuzz import harness
from fuzz.targets import TARGETS, Target
from vrmi import limits
from vrmi.recording import SessionWriter, codec, open_session
from vrmi.records import Intrinsics, PoseFrame, SessionHeader
from vrmi.streaming import wire
from vrmi.streaming.errors import WireError

# Targets whose reproducers (tests/fuzz/crashes/<target>/) still break the contract: the bug,
# and where it is. Their short run is expected to fail; once fixed it passes, strict xfail turns
# that into a failure, and the entry goes (the reproducer stays, replayed as a regression input).
KNOWN: dict[str, str] = {}


@pytest.mark.parametrize("name", [
    pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=KNOWN[n])) if n in KNOWN else n
    for n in TARGETS])
def test_short_run(name: str) -> None:
    count, failures = harness.short_run(name, first_only=name in KNOWN)
    assert not failures, "\n".join(f"{f.summary()} (input {f.data[:60]!r}...)" for f in failures)
    assert count >= TARGETS[name].short_inputs


def test_every_target_has_a_small_corpus() -> None:
    for name, target in TARGETS.items():
        files = sorted((harness.CORPUS / name).glob("*"))
        assert files, f"{name}: no corpus"
        assert all(f.stat().st_size <= max(target.max_len, 1 << 14) for f in files), name
    total = sum(f.stat().st_size for f in harness.CORPUS.rglob("*") if f.is_file())
    assert total < 4 << 20, f"the corpus holds {total} bytes"


def _raise_key_error(data: bytes) -> None:
    {}[data]


def _grow(data: bytes) -> None:
    block = b"x" * (96 << 20)  # written, so resident
    assert block


def test_harness_catches_what_escapes_and_what_grows(monkeypatch) -> None:
    monkeypatch.setitem(TARGETS, "raises", Target(_raise_key_error, "test"))
    monkeypatch.setitem(TARGETS, "grows", Target(_grow, "test"))
    monkeypatch.setitem(TARGETS, "allowed", Target(wire.decode_pose, "test"))
    monkeypatch.setattr(harness, "MEMORY_LIMIT_MB", 48)
    failure = harness.check("raises", b"x")
    assert failure is not None and failure.kind == "KeyError" and "_raise_key_error" in failure.where
    failure = harness.check("grows", b"")
    assert failure is not None and failure.kind == "MemoryBound"
    assert harness.check("allowed", b"\x01") is None  # a WireError is the decoder's refusal


def test_mutations_are_seeded() -> None:
    corpus = [b'{"kind":"ping","t":1}', bytes(range(40))]
    runs = [[harness.mutate(corpus[i % 2], rng, corpus, 4096) for i in range(50)]
            for rng in (random.Random("s"), random.Random("s"))]
    assert runs[0] == runs[1] and len(set(runs[0])) > 40


# --- Encode then decode (hypothesis) --------------------------------------------------------

PROPERTY = settings(derandomize=True, database=None, deadline=None, max_examples=60,
                    suppress_health_check=[HealthCheck.too_slow])
unit = st.floats(-1, 1, allow_nan=False)
quaternion = st.tuples(unit, unit, unit, unit).filter(lambda q: np.linalg.norm(q) > 0.1).map(
    lambda q: np.array(q) / np.linalg.norm(q))


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(2 * np.arccos(np.clip(np.abs((a * b).sum(axis=1)), 0, 1)))


@PROPERTY
@given(seq=st.integers(0, 2**32 - 1), capture_us=st.integers(-2**63, 2**63 - 1), tracked=st.booleans(),
       confidence=st.floats(0, 1), translation=st.tuples(*[st.floats(-3.27, 3.27)] * 3),
       quats=st.lists(quaternion, max_size=24))
def test_pose_round_trip(seq, capture_us, tracked, confidence, translation, quats) -> None:
    q = np.array(quats).reshape(-1, 4)
    data = wire.encode_pose(wire.WirePose(seq, capture_us, tracked, confidence, np.array(translation), q))
    assert len(data) == 23 + 4 * len(q)
    back = wire.decode_pose(data)
    assert (back.seq, back.capture_us, back.tracked) == (seq, capture_us, tracked)
    assert abs(back.confidence - confidence) <= 0.5 / 255 + 1e-12
    assert np.all(np.abs(back.translation - translation) <= 0.5e-4 + 1e-12)
    assert back.quats.shape == q.shape and np.all(_angle_deg(back.quats, q) < 0.25)


@PROPERTY
@given(blob=st.sampled_from(sorted(wire.BLOB_KINDS)), piece=st.binary(max_size=3000),
       repeat=st.integers(1, 60))
def test_blob_chunks_round_trip(blob, piece, repeat) -> None:
    data = piece * repeat  # up to ~180 KB: several chunks, the last one short
    chunks = [wire.decode_chunk(c) for c in wire.split_blob(blob, data)]
    assert [c.index for c in chunks] == list(range(wire.chunk_count(len(data))))
    assert {(c.blob, c.count, c.size, c.digest) for c in chunks} == \
        {(blob, len(chunks), len(data), hashlib.sha256(data).digest())}
    assert b"".join(c.data for c in chunks) == data


json_value = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False, allow_infinity=False) | st.text(),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=30)


def _has_wide_integer(value) -> bool:
    if isinstance(value, dict):
        return any(_has_wide_integer(v) for v in value.values())
    if isinstance(value, list):
        return any(_has_wide_integer(v) for v in value)
    return isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 2**63


@PROPERTY
@given(kind=st.text(), fields=st.dictionaries(st.text(max_size=8).filter(lambda k: k != "kind"), json_value,
                                              max_size=6))
def test_control_round_trip(kind, fields) -> None:
    message = {"kind": kind, **fields}
    try:
        data = wire.encode_control(message)
    except WireError:  # refused only when too long for a control message or beyond 64 bits
        assert len(json.dumps(message, separators=(",", ":")).encode()) + 2 > wire.MAX_CONTROL \
            or _has_wide_integer(message)
        return
    assert wire.message_type(data) == wire.CONTROL
    assert wire.decode_control(data) == message


@PROPERTY
@given(messages=st.lists(st.binary(max_size=300), max_size=8),
       cuts=st.lists(st.integers(0, 3000), max_size=12))
def test_stream_framing_round_trip(messages, cuts) -> None:
    stream = b"".join(wire.frame_stream(m) for m in messages)
    points = [0, *sorted({min(c, len(stream)) for c in cuts}), len(stream)]
    decoder = wire.StreamDecoder()
    got = [m for a, b in zip(points, points[1:]) for m in decoder.feed(stream[a:b])]
    assert got == messages


def _read_timed(blob: bytes, head: int) -> list[tuple[int, bytes]]:
    """A timed blob's items as docs/protocol.md lays them out (the page's decodeTimed reads it)."""
    items, pos = [], head
    while pos < len(blob):
        capture_us, n = struct.unpack_from("<qI", blob, pos)
        items.append((capture_us, blob[pos + 12:pos + 12 + n]))
        pos += 12 + n
    assert pos == len(blob)
    return items


@PROPERTY
@given(items=st.lists(st.tuples(st.integers(-2**63, 2**63 - 1), st.binary(max_size=64)), max_size=8),
       recording=st.binary(max_size=100))
def test_timed_blobs_as_documented(items, recording) -> None:
    assert _read_timed(wire.pack_timed("meshes", items), 0) == items
    keyframes = wire.pack_keyframes(recording, items)
    assert keyframes[:32] == hashlib.sha256(recording).digest()
    assert _read_timed(keyframes, 32) == items


finite = st.floats(-1e6, 1e6, allow_nan=False)


@st.composite
def cameras(draw) -> Intrinsics:
    """Any camera the reader takes: positive focal lengths, the principal point in the image."""
    w, h = draw(st.integers(1, 10**4)), draw(st.integers(1, 10**4))
    focal = st.floats(1e-3, 1e6, allow_nan=False)
    return Intrinsics(draw(focal), draw(focal), draw(st.floats(0, w)), draw(st.floats(0, h)), w, h,
                      draw(st.sampled_from(["file", "default-fov"])))


@st.composite
def headers(draw) -> SessionHeader:
    """Any header the reader takes (the writer refuses what the reader would): unique joint
    names, each joint's parent before it, a positive scale."""
    j = draw(st.integers(1, 6))
    return SessionHeader(
        hand_model=draw(st.sampled_from(["anny", "mano"])), side=draw(st.sampled_from(["right", "left"])),
        betas=np.array(draw(st.lists(finite, max_size=10))), scale=draw(st.floats(1e-6, 1e6)),
        scale_source=draw(st.text(min_size=1, max_size=20)),
        joint_names=tuple(draw(st.lists(st.text(min_size=1, max_size=10), min_size=j, max_size=j,
                                        unique=True))),
        parents=np.array([-1] + [draw(st.integers(-1, i - 1)) for i in range(1, j)]),
        intrinsics=draw(cameras()), source_fps=draw(st.floats(0, 1000)))


def _arrays(draw, shape: tuple[int, ...]) -> np.ndarray:
    n = int(np.prod(shape))
    return np.array(draw(st.lists(finite, min_size=n, max_size=n))).reshape(shape)


@st.composite
def frames(draw, n_joints: int, index: int = 0, time_s: float = 0.0) -> PoseFrame:
    tracked = draw(st.booleans())
    confidence = draw(st.floats(0, 1)) if tracked else 0.0
    if not tracked:
        return PoseFrame(index, time_s, False, confidence)
    return PoseFrame(index, time_s, True, confidence, _arrays(draw, (n_joints, 4)), _arrays(draw, (3,)),
                     _arrays(draw, (codec.N_KEYPOINTS, 2)))


def _same(a: object, b: object) -> bool:
    """Dataclasses field by field, arrays by value."""
    for f in dataclasses.fields(a):  # type: ignore[arg-type]
        x, y = getattr(a, f.name), getattr(b, f.name)
        same = (x is None) == (y is None) and (x is None or np.array_equal(x, y)) \
            if isinstance(x, np.ndarray) or isinstance(y, np.ndarray) else x == y
        if not same:
            return False
    return True


@PROPERTY
@given(header=headers(), data=st.data())
def test_session_records_round_trip(header, data) -> None:
    back = codec.header_from_json(json.loads(codec.dumps(codec.header_to_json(header))))
    assert _same(back, header)
    frame = data.draw(frames(len(header.joint_names), data.draw(st.integers(0, 10**6)),
                             data.draw(st.floats(0, limits.MAX_TIME_S))))
    message = json.loads(codec.dumps(codec.frame_to_json(frame, len(header.joint_names))))
    assert _same(codec.frame_from_json(message, len(header.joint_names)), frame)


@settings(PROPERTY, max_examples=15)
@given(header=headers(), data=st.data())
def test_session_file_round_trip(header, data) -> None:
    """SessionWriter then open_session: the same header, frames, blob and summary."""
    n_joints, written, time_s = len(header.joint_names), [], 0.0
    for index in sorted(data.draw(st.sets(st.integers(0, 10**4), max_size=5))):
        time_s += data.draw(st.floats(0, 10))
        written.append(data.draw(frames(n_joints, index, time_s)))
    blob, summary = data.draw(st.binary(max_size=300)), {"frames": len(written)}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "s.mcap"
        with SessionWriter(path, header, compression=data.draw(st.sampled_from(["zstd", "lz4"]))) as w:
            for f in written:
                w.write_pose(f)
            w.write_blob("/vrmi/video", time_s, blob, {"index": 0, "format": "jpeg"})
            w.write_summary(summary)
        s = open_session(path)
        assert s.complete and _same(s.header, header) and len(s) == len(written)
        assert all(_same(a, b) for a, b in zip(s.frames, written))
        assert s.blobs("/vrmi/video") == [(time_s, {"index": 0, "format": "jpeg"}, blob)]
        assert s.summary == summary
