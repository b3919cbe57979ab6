"""The wire format: round trips, quantisation error, versioning, malformed input,
and the JavaScript decoder (src/vrmi/web/wire.js) held to the Python encoder."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from vrmi.streaming import wire
from vrmi.streaming.errors import WireError

JS = Path(__file__).parent / "js" / "wire_check.mjs"


def _pose(n: int = 16, seed: int = 0, seq: int = 7, capture_us: int = 1_797_000_000_123_456) -> wire.WirePose:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    return wire.WirePose(seq, capture_us, True, 0.8, np.array([0.01, -0.2, 0.45]),
                         q / np.linalg.norm(q, axis=1, keepdims=True))


def test_pose_round_trip_and_size():
    p = _pose()
    data = wire.encode_pose(p)
    assert len(data) == 87 <= 100
    back = wire.decode_pose(data)
    assert (back.seq, back.capture_us, back.tracked) == (p.seq, p.capture_us, True)
    assert back.confidence == pytest.approx(0.8, abs=1 / 255)
    assert np.allclose(back.translation, p.translation, atol=0.5e-4)
    dots = np.abs((back.quats * p.quats).sum(axis=1))
    assert np.all(dots > np.cos(np.radians(0.25) / 2))


def test_quantisation_error_bound():
    q = np.random.default_rng(1).normal(size=(50_000, 4))
    err = wire.quaternion_error_deg(q)
    assert err.max() < 0.25
    assert 0.01 < np.median(err) < 0.15  # the codes are really lossy, and not by much


def test_untracked_pose_and_sequence_wrap():
    p = wire.WirePose(2**32 + 5, -1, False, 0.0, np.zeros(3), np.zeros((0, 4)))
    data = wire.encode_pose(p)
    assert len(data) == 23
    back = wire.decode_pose(data)
    assert back.seq == 5 and back.capture_us == -1 and not back.tracked and back.quats.shape == (0, 4)


@pytest.mark.parametrize("kind", ["pose", "chunk", "control"])
def test_other_versions_are_refused(kind):
    data = bytearray({"pose": lambda: wire.encode_pose(_pose()),
                      "chunk": lambda: wire.split_blob("texture", b"abc")[0],
                      "control": lambda: wire.encode_control({"kind": "ping"})}[kind]())
    data[0] = 2
    decode = {"pose": wire.decode_pose, "chunk": wire.decode_chunk, "control": wire.decode_control}[kind]
    with pytest.raises(WireError, match="version 2"):
        decode(bytes(data))
    with pytest.raises(WireError, match="version 2"):
        wire.message_type(bytes(data))


def test_truncated_and_padded_poses_are_refused():
    data = wire.encode_pose(_pose())
    for n in range(len(data)):
        with pytest.raises(WireError):
            wire.decode_pose(data[:n])
    with pytest.raises(WireError, match="expected"):
        wire.decode_pose(data + b"\0")
    wrong = bytearray(data)
    wrong[1] = wire.CONTROL
    with pytest.raises(WireError, match="not a pose"):
        wire.decode_pose(bytes(wrong))


def test_blob_chunks_round_trip_and_hash_checks():
    blob = np.random.default_rng(2).bytes(3 * wire.CHUNK_SIZE + 1000)
    chunks = wire.split_blob("texture", blob)
    assert len(chunks) == 4 and max(map(len, chunks)) <= wire.MAX_MESSAGE
    parts = [wire.decode_chunk(c) for c in chunks]
    assert b"".join(p.data for p in parts) == blob
    assert parts[0].digest == hashlib.sha256(blob).digest()
    tampered = bytearray(chunks[1])
    tampered[-1] ^= 1
    with pytest.raises(WireError, match="SHA-256"):
        wire.decode_chunk(bytes(tampered))
    with pytest.raises(WireError, match="data bytes"):
        wire.decode_chunk(chunks[1][:-1])
    bad_index = bytearray(chunks[0])
    bad_index[4] = 9  # index 9 of 4
    with pytest.raises(WireError, match="not a valid piece"):
        wire.decode_chunk(bytes(bad_index))
    with pytest.raises(WireError, match="unknown kind"):
        wire.split_blob("video", b"x")


def test_control_messages():
    assert wire.decode_control(wire.encode_control({"kind": "ping", "t": 3})) == {"kind": "ping", "t": 3}
    for body in (b"\xff\xfe", b"[1, 2]", b'{"t": 1}', b"{not json"):
        with pytest.raises(WireError):
            wire.decode_control(bytes([1, wire.CONTROL]) + body)
    with pytest.raises(WireError, match="at most"):
        wire.encode_control({"kind": "x", "pad": "a" * wire.MAX_CONTROL})
    with pytest.raises(WireError, match="unknown type"):
        wire.message_type(bytes([1, 9]))
    with pytest.raises(WireError, match="at most"):
        wire.message_type(bytes([1, 1]) + bytes(wire.MAX_MESSAGE))


def test_stream_framing_splits_and_refuses_oversized_lengths():
    msgs = [wire.encode_pose(_pose(seed=i)) for i in range(3)]
    stream = b"".join(map(wire.frame_stream, msgs))
    d = wire.StreamDecoder()
    got = d.feed(stream[:50]) + d.feed(stream[50:200]) + d.feed(stream[200:])
    assert got == msgs
    with pytest.raises(WireError, match="at most"):
        wire.StreamDecoder().feed((wire.MAX_MESSAGE + 1).to_bytes(4, "little"))


@pytest.mark.skipif(shutil.which("node") is None, reason="node is not installed")
def test_javascript_decoder_matches_python():
    poses = [_pose(seed=s, seq=s) for s in range(5)] + [
        wire.WirePose(9, 5, False, 0.0, np.zeros(3), np.zeros((0, 4)))]
    recording = b"".join(wire.encode_pose(p) for p in poses)
    bad = bytearray(wire.encode_pose(poses[0]))
    bad[0] = 2
    items = [{"hex": wire.encode_pose(p).hex(), "as": "pose"} for p in poses]
    items += [{"hex": recording.hex(), "as": "recording"},
              {"hex": wire.encode_control({"kind": "state", "n": [1]}).hex(), "as": "control"},
              {"hex": bytes(bad).hex(), "as": "pose"},
              {"hex": wire.encode_pose(poses[0])[:40].hex(), "as": "pose"},
              {"hex": (bytes([1, 3]) + b"{oops").hex(), "as": "control"},
              {"hex": json.dumps({"kind": "ping", "t": 5}).encode().hex(), "as": "encode-control"}]
    r = subprocess.run(["node", str(JS)], input=json.dumps(items), capture_output=True, text=True,
                       timeout=30, check=True)
    out = json.loads(r.stdout)
    for p, js in zip(poses, out[:6]):
        py = wire.decode_pose(wire.encode_pose(p))
        assert js["seq"] == py.seq and js["captureUs"] == py.capture_us and js["tracked"] == py.tracked
        assert np.allclose(js["translation"], py.translation, atol=1e-9)
        assert np.allclose(np.reshape(js["quats"], (-1, 4)), py.quats, atol=1e-6)
    assert [f["seq"] for f in out[6]] == [p.seq for p in poses]
    assert out[7] == {"kind": "state", "n": [1]}
    assert out[8]["wireError"] and "version 2" in out[8]["error"]
    assert out[9]["wireError"] and "87 expected" in out[9]["error"]
    assert out[10]["wireError"]
    assert wire.decode_control(bytes.fromhex(out[11])) == {"kind": "ping", "t": 5}


@pytest.mark.skipif(shutil.which("node") is None, reason="node is not installed")
@pytest.mark.parametrize("blob", ["meshes", "keyframes"])
def test_timed_blob_round_trips_through_the_javascript_decoder(blob):
    """Meshes are timed items; keyframes the same after the SHA-256 of their recording."""
    items = [(0, b"item-0"), (33_333, b""), (2**40, bytes(range(256)) * 3)]
    recording = b"the recording's pose frames"
    packed = wire.pack_timed(blob, items) if blob == "meshes" else wire.pack_keyframes(recording, items)
    head = 0 if blob == "meshes" else 32
    assert len(packed) == head + sum(12 + len(d) for _, d in items)
    checks = [{"hex": packed.hex(), "as": blob}, {"hex": packed[:-1].hex(), "as": blob},
              {"hex": packed[:head + 5].hex(), "as": blob}]
    if blob == "keyframes":
        checks.append({"hex": packed[:31].hex(), "as": blob})
    r = subprocess.run(["node", str(JS)], input=json.dumps(checks), capture_output=True, text=True,
                       timeout=30, check=True)
    whole, cut, stub, *headless = json.loads(r.stdout)
    if blob == "keyframes":
        assert whole["recording"] == hashlib.sha256(recording).hexdigest()
        whole = whole["items"]
        assert headless[0]["wireError"] and "no recording's SHA-256" in headless[0]["error"]
    assert [(m["captureUs"], bytes.fromhex(m["hex"])) for m in whole] == items
    assert cut["wireError"] and cut["error"].startswith(blob) and "runs past the end" in cut["error"]
    assert stub["wireError"] and "truncated" in stub["error"]
    with pytest.raises(WireError, match=f"{blob}: .* at most"):
        wire.pack_timed(blob, [(0, bytes(wire.MAX_BLOB))])


def test_upload_thins_a_long_recordings_key_frames_to_fit_one_blob(monkeypatch):
    from vrmi.pipeline.upload import keyframes_blob

    monkeypatch.setattr(wire, "MAX_BLOB", 1000)
    partials = [(k / 10, {"index": k}, bytes([k]) * 300) for k in range(10)]  # 3120 bytes packed
    timed = lambda kept: wire.pack_keyframes(b"poses", [(round(t * 1e6), d) for t, _, d in kept])  # noqa: E731
    assert keyframes_blob(partials[:3], b"poses") == (timed(partials[:3]), 1)
    blob, step = keyframes_blob(partials, b"poses")
    assert step == 4 and blob == timed(partials[::4]) and len(blob) <= 1000


def test_a_code_past_the_unit_sphere_still_decodes_to_a_rotation():
    """Three components at their largest (no encoder makes them): scaled back to unit length,
    as the page's decoder does, so the bone it drives is rotated, not sheared."""
    code = np.array([(2 << 30) | (1023 << 20) | (1023 << 10) | 1023], np.uint32)
    q = wire.unpack_quats(code)
    assert np.linalg.norm(q[0]) == pytest.approx(1.0)
    assert q[0, 2] == 0.0 and np.allclose(q[0, [0, 1, 3]], 1 / np.sqrt(3))


def test_the_pages_landmarks_encoder_matches_the_servers_decoder():
    """wire.js's encodeLandmarks (the patient's page) -> streaming.landmarks' decoder, with a
    hand and without."""
    from vrmi.streaming.landmarks import HandLandmarks, WireLandmarks, decode_landmarks, encode_landmarks

    rng = np.random.default_rng(3)
    image, world = rng.uniform(0, 1, (21, 2)), rng.uniform(-0.1, 0.1, (21, 3))
    found = {"seq": 9, "captureUs": 1_797_000_000_123_456, "score": 0.9, "width": 640,
             "height": 360, "side": "left", "image": image.tolist(), "world": world.tolist()}
    lost = {**found, "image": None, "world": None, "side": "right"}
    items = [{"hex": json.dumps(m).encode().hex(), "as": "encode-landmarks"} for m in (found, lost)]
    r = subprocess.run(["node", str(JS)], input=json.dumps(items), capture_output=True, text=True,
                       timeout=30, check=True)
    with_hand, without = (bytes.fromhex(h) for h in json.loads(r.stdout))
    m = decode_landmarks(with_hand)
    assert (m.seq, m.capture_us, m.width, m.height, m.side, m.found) == (9, found["captureUs"], 640, 360,
                                                                        "left", True)
    assert np.allclose(m.image, image, atol=1e-6) and np.allclose(m.world, world, atol=1e-7)
    assert with_hand == encode_landmarks(WireLandmarks(9, found["captureUs"], True, 0.9, 640, 360,
                                                       "left", image, world))
    assert len(without) == 24 and not decode_landmarks(without).found
    # Both hands in view: the second after the first, 868 bytes, the one-hand frame unchanged.
    image2, world2 = rng.uniform(0, 1, (21, 2)), rng.uniform(-0.1, 0.1, (21, 3))
    two = {**found, "second": {"score": 0.8, "side": "right", "image": image2.tolist(),
                               "world": world2.tolist()}}
    r = subprocess.run(["node", str(JS)], input=json.dumps([{"hex": json.dumps(two).encode().hex(),
                                                             "as": "encode-landmarks"}]),
                       capture_output=True, text=True, timeout=30, check=True)
    (both,) = (bytes.fromhex(h) for h in json.loads(r.stdout))
    m = decode_landmarks(both)
    assert len(both) == 868 and both[:444] == bytes([with_hand[0], with_hand[1], 3]) + with_hand[3:]
    assert m.side == "left" and m.second is not None and m.second.side == "right"
    assert m.second.score == pytest.approx(0.8, abs=1 / 255)
    assert np.allclose(m.second.world, world2, atol=1e-7)
    assert [h.side for h in m.hands()] == ["left", "right"] and np.allclose(m.second.image, image2, atol=1e-6)
    assert both == encode_landmarks(WireLandmarks(9, found["captureUs"], True, 0.9, 640, 360, "left",
                                                  image, world, HandLandmarks(0.8, "right", image2, world2)))
    for bad, why in ((both[:-4], "868 expected"), (bytes([*both[:2], 2]) + both[3:], "without a first"),
                     (both[:445] + b"\x07" + both[446:], "second hand's side")):
        with pytest.raises(WireError, match=why):
            decode_landmarks(bad)


def test_a_pose_frame_with_a_second_hand():
    """Both hands in one frame (flag bit 1): 9 + 4n bytes more; each hand its own translation,
    rotations and tracked flag; Python and the page read it alike, in a recording too; a
    one-hand frame is as before, and a frame that says a second hand follows but lacks it is
    refused."""
    rng = np.random.default_rng(5)
    q1, q2 = (q / np.linalg.norm(q, axis=1, keepdims=True) for q in rng.normal(size=(2, 16, 4)))
    one = wire.WirePose(7, 1_700_000_000_000_000, True, 0.8, np.array([-0.1, 0.02, 0.45]), q1)
    second = wire.WirePose(7, one.capture_us, True, 0.6, np.array([0.12, 0.03, 0.5]), q2)
    lost = wire.WirePose(7, one.capture_us, False, 0.0, np.zeros(3), np.zeros((0, 4)))
    both, gone = (wire.encode_pose(dataclasses.replace(one, second=s)) for s in (second, lost))
    assert len(wire.encode_pose(one)) == 87 and len(both) == 87 + 9 + 64 and len(gone) == 96
    back = wire.decode_pose(both)
    assert back.second is not None and back.second.tracked and back.second.seq == 7
    assert np.allclose(back.second.translation, second.translation, atol=1e-4)
    assert np.allclose(np.abs((back.second.quats * q2).sum(1)), 1, atol=1e-4)
    assert np.allclose(back.translation, one.translation, atol=1e-4)
    assert wire.decode_pose(gone).second.tracked is False
    assert wire.decode_pose(wire.encode_pose(one)).second is None
    for bad in (both[:-1], both + b"\0", both[:90]):
        with pytest.raises(wire.WireError, match="second hand"):
            wire.decode_pose(bad)
    items = [{"hex": both.hex(), "as": "pose"},
             {"hex": (both + wire.encode_pose(one) + gone).hex(), "as": "recording"},
             {"hex": both[:-1].hex(), "as": "pose"}]
    r = subprocess.run(["node", str(JS)], input=json.dumps(items), capture_output=True, text=True,
                       timeout=30, check=True)
    pose, recording, short = json.loads(r.stdout)
    assert np.allclose(pose["second"]["translation"], second.translation, atol=1e-4) and pose["size"] == 160
    quats = np.array([pose["second"]["quats"][str(i)] for i in range(64)]).reshape(16, 4)
    assert np.allclose(np.abs((quats * q2).sum(1)), 1, atol=1e-4)
    assert [f["second"] is None for f in recording] == [False, True, False]
    assert recording[2]["second"]["tracked"] is False
    assert short["wireError"] and "second hand" in short["error"]
