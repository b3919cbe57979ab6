"""A session's second hand (since 1.3): written beside the first on its own topics, read as
Session.second; the first hand's messages as a one-hand session's; bad uses refused."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from test_recording import FRAMES, assert_frames_equal, make_frame, make_header
from vrmi.recording import SessionError, SessionWriter, codec, open_session
from vrmi.records import AngleFrame, MeshSessionHeader


def _second_header():
    return dataclasses.replace(make_header(), side="right", betas=np.array([1.0, 0.0, -0.5]))


def _angles(i: int) -> AngleFrame:
    return AngleFrame(i, i / 30, ("wrist_flexion",), np.array([float(i)]), np.array([0.9]))


def _other(f):
    """The second hand's frame beside the first's f: other values, the same index and time."""
    return dataclasses.replace(make_frame(f.index + 10), index=f.index, time_s=f.time_s) if f.tracked else f


def _write_two(path: Path) -> None:
    with SessionWriter(path, make_header(), second=_second_header()) as w:
        for f in FRAMES:
            w.write_pose(f)
            w.write_pose(_other(f), hand=1)
            w.write_angles(_angles(f.index), hand=1)
        w.write_summary({"hands": 2})


def _messages(path: Path) -> dict[str, list[bytes]]:
    with open(path, "rb") as f:
        out: dict[str, list[bytes]] = {}
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append(message.data)
        return out


def test_two_hands_round_trip(tmp_path):
    path = tmp_path / "two.mcap"
    _write_two(path)
    s = open_session(path)
    assert s.header.side == "left" and s.second is not None and s.second.second is None
    assert s.second.header.side == "right"
    np.testing.assert_array_equal(s.second.header.betas, [1.0, 0.0, -0.5])
    assert len(s) == len(s.second) == len(FRAMES)
    for got, want in zip(s.frames, FRAMES):
        assert_frames_equal(got, want)
    for got, want in zip(s.second.frames, FRAMES):
        assert_frames_equal(got, _other(want))
    assert s.angles is None and s.second.angles is not None
    assert s.second.angles.degrees[:, 0].tolist() == [f.index for f in FRAMES]
    assert s.second.summary == s.summary == {"hands": 2}
    assert s.blob_channels == ()  # the second hand's topics are no blob channels
    assert s.second.quats.shape == s.quats.shape


def test_the_first_hand_is_stored_as_in_a_one_hand_session(tmp_path):
    """So a 1.2 reader, which lists the second hand's topics among its blob channels, reads
    the first hand as before."""
    _write_two(tmp_path / "two.mcap")
    with SessionWriter(tmp_path / "one.mcap", make_header()) as w:
        for f in FRAMES:
            w.write_pose(f)
    two, one = _messages(tmp_path / "two.mcap"), _messages(tmp_path / "one.mcap")
    for topic in (codec.HEADER_TOPIC, codec.POSE_TOPIC):
        assert two[topic] == one[topic], topic
    assert set(two) - set(one) == {codec.SECOND_HEADER_TOPIC, codec.SECOND_POSE_TOPIC,
                                   codec.SECOND_ANGLES_TOPIC, codec.SUMMARY_TOPIC}
    assert json.loads(two[codec.HEADER_TOPIC][0])["format"] == "vrmi.session/1.3"
    assert open_session(tmp_path / "one.mcap").second is None


def test_a_second_hand_is_given_to_the_writer_and_is_a_hand(tmp_path):
    with SessionWriter(tmp_path / "one.mcap", make_header()) as w:
        with pytest.raises(SessionError, match="no hand 1 in this session"):
            w.write_pose(FRAMES[0], hand=1)
    mesh = MeshSessionHeader(make_header().intrinsics, 30.0)
    with pytest.raises(SessionError, match="a mesh-only session holds no second hand"):
        SessionWriter(tmp_path / "m.mcap", mesh, second=make_header())
    with pytest.raises(SessionError, match="second hand's header is not a hand's"):
        SessionWriter(tmp_path / "m.mcap", make_header(), second=mesh)  # type: ignore[arg-type]
    with SessionWriter(tmp_path / "two.mcap", make_header(), second=_second_header()) as w:
        w.write_pose(FRAMES[1], hand=1)
        with pytest.raises(SessionError, match="frame index 0 comes after 1"):
            w.write_pose(FRAMES[0], hand=1)
        w.write_pose(FRAMES[0])  # each hand its own order


def _raw(path: Path, topics: list[str]) -> None:
    """A session of a header, then one message on each of topics (a header or a pose)."""
    header = json.dumps(codec.header_to_json(make_header())).encode()
    pose = json.dumps(codec.frame_to_json(FRAMES[0], 5)).encode()
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema("vrmi.SessionHeader", "jsonschema", b"{}")
        for i, topic in enumerate([codec.HEADER_TOPIC, *topics]):
            channel = w.register_channel(topic, "json", schema)
            w.add_message(channel, log_time=0, publish_time=0,
                          data=header if topic.endswith("header") else pose, sequence=i)
        w.finish()


def test_a_second_hand_out_of_place_is_damage(tmp_path):
    _raw(tmp_path / "a.mcap", [codec.SECOND_POSE_TOPIC])
    with pytest.raises(SessionError, match=r"a.mcap: damaged session \(a /vrmi/hand/1/pose "
                                           r"message before /vrmi/hand/1/header\)"):
        open_session(tmp_path / "a.mcap")
    _raw(tmp_path / "b.mcap", [codec.SECOND_HEADER_TOPIC, codec.SECOND_HEADER_TOPIC])
    with pytest.raises(SessionError, match=r"damaged session \(a second /vrmi/hand/1/header"):
        open_session(tmp_path / "b.mcap")
    _raw(tmp_path / "c.mcap", [codec.SECOND_HEADER_TOPIC, codec.SECOND_POSE_TOPIC])
    assert len(open_session(tmp_path / "c.mcap").second) == 1
