from __future__ import annotations

import json
import os
import shutil
import stat
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from vrmi.errors import VrmiError
from vrmi.recording import Session, SessionError, SessionWriter, codec, open_session
from vrmi.records import Intrinsics, MeshSessionHeader, PoseFrame, SessionHeader

J = 5


def make_header() -> SessionHeader:
    return SessionHeader(
        hand_model="anny", side="left", betas=np.array([0.5, -1.25, 2.0]), scale=1.07,
        scale_source="user-hand-length", joint_names=tuple(f"j{i}" for i in range(J)),
        parents=np.array([-1, 0, 1, 2, 0]),
        intrinsics=Intrinsics(fx=612.5, fy=611.0, cx=320.25, cy=239.5, width=640, height=480,
                              source="default-fov"),
        source_fps=29.97)


def make_frame(i: int, tracked: bool = True) -> PoseFrame:
    """Frame i at i/30 s; values differ per frame so a mix-up between frames shows."""
    if not tracked:
        return PoseFrame(index=i, time_s=i / 30, tracked=False, confidence=0.0)
    rng = np.random.default_rng(i)
    quats = rng.normal(size=(J, 4))
    return PoseFrame(index=i, time_s=i / 30, tracked=True, confidence=0.5 + i / 100,
                     quats=quats / np.linalg.norm(quats, axis=1, keepdims=True),
                     translation=rng.normal(size=3), keypoints2d=rng.uniform(0, 640, (21, 2)))


def assert_frames_equal(got: PoseFrame, want: PoseFrame) -> None:
    assert (got.index, got.time_s, got.tracked, got.confidence) == \
        (want.index, want.time_s, want.tracked, want.confidence)
    for field in ("quats", "translation", "keypoints2d"):
        a, b = getattr(got, field), getattr(want, field)
        assert (a is None) == (b is None), field
        if b is not None:
            np.testing.assert_array_equal(a, b)


def write(path: Path, frames: list[PoseFrame], **kwargs) -> None:
    with SessionWriter(path, make_header(), **kwargs) as w:
        for frame in frames:
            w.write_pose(frame)


FRAMES = [make_frame(0), make_frame(1), make_frame(2, tracked=False), make_frame(3),
          make_frame(4, tracked=False), make_frame(5)]


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_round_trip_header_frames_and_summary(tmp_path: Path, compression: str) -> None:
    path = tmp_path / "s.mcap"
    with SessionWriter(path, make_header(), compression=compression) as w:
        for frame in FRAMES:
            w.write_pose(frame)
        w.write_summary({"frames": 6, "lost": [2, 4], "note": "ok"})
    s = open_session(path)
    header, want = s.header, make_header()
    assert (header.hand_model, header.side, header.scale, header.scale_source,
            header.joint_names, header.intrinsics, header.source_fps) == \
        (want.hand_model, want.side, want.scale, want.scale_source, want.joint_names,
         want.intrinsics, want.source_fps)
    np.testing.assert_array_equal(header.betas, want.betas)
    np.testing.assert_array_equal(header.parents, want.parents)
    assert header.parents.dtype.kind == "i"
    assert len(s) == 6 and s.complete
    for got, frame in zip(s.frames, FRAMES):
        assert_frames_equal(got, frame)
    assert s.summary == {"frames": 6, "lost": [2, 4], "note": "ok"}
    assert not path.with_name("s.mcap.partial").exists()


def test_stacked_arrays_are_nan_where_untracked(tmp_path: Path) -> None:
    write(tmp_path / "s.mcap", FRAMES)
    s = open_session(tmp_path / "s.mcap")
    assert s.quats.shape == (6, J, 4) and s.translations.shape == (6, 3)
    assert s.keypoints2d.shape == (6, 21, 2)
    np.testing.assert_array_equal(s.tracked, [True, True, False, True, False, True])
    np.testing.assert_array_equal(s.times, [f.time_s for f in FRAMES])
    for arr in (s.quats, s.translations, s.keypoints2d):
        assert np.isnan(arr[~s.tracked]).all() and not np.isnan(arr[s.tracked]).any()
    np.testing.assert_array_equal(s.quats[3], FRAMES[3].quats)
    np.testing.assert_array_equal(s.translations[5], FRAMES[5].translation)
    assert s.summary is None


def test_frame_at_picks_last_frame_not_after_t(tmp_path: Path) -> None:
    write(tmp_path / "s.mcap", FRAMES)
    s = open_session(tmp_path / "s.mcap")
    assert s.frame_at(2 / 30).index == 2
    assert s.frame_at(2 / 30 - 1e-9).index == 1
    assert s.frame_at(0.099).index == 2
    assert s.frame_at(-5.0).index == 0
    assert s.frame_at(100.0).index == 5
    assert s.frame(-1).index == 5


def test_blobs_round_trip_per_channel(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    every_byte = bytes(range(256))
    with SessionWriter(path, make_header()) as w:
        for frame in FRAMES[:3]:
            w.write_pose(frame)
            w.write_blob("/vrmi/video", frame.time_s, every_byte + bytes([frame.index]),
                         {"index": frame.index, "format": "jpeg"})
        w.write_blob("/vrmi/texture", 0.5, b"\x89PNG", {"format": "png", "size": [2, 3]})
        w.write_blob("/vrmi/mesh", 0.5, b"", {"format": "draco"})
    s = open_session(path)
    assert s.blob_channels == ("/vrmi/video", "/vrmi/texture", "/vrmi/mesh")
    video = s.blobs("/vrmi/video")
    assert [(t, meta) for t, meta, _ in video] == \
        [(f.time_s, {"index": f.index, "format": "jpeg"}) for f in FRAMES[:3]]
    assert [data for _, _, data in video] == [every_byte + bytes([i]) for i in range(3)]
    assert s.blobs("/vrmi/texture") == [(0.5, {"format": "png", "size": [2, 3]}, b"\x89PNG")]
    assert s.blobs("/vrmi/mesh") == [(0.5, {"format": "draco"}, b"")]
    assert s.blobs("/vrmi/absent") == []


def test_file_is_plain_mcap_with_json_schemas(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    with SessionWriter(path, make_header()) as w:
        w.write_pose(FRAMES[0])
        w.write_blob("/vrmi/video", 0.0, b"jpg", {"format": "jpeg", "index": 0})
        w.write_blob("/vrmi/mesh", 0.0, b"drc", {"format": "draco"})
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = [channel.topic for _, channel, _ in reader.iter_messages()]
    assert topics[0] == "/vrmi/header"
    channels = {c.topic: c for c in summary.channels.values()}
    assert {c.message_encoding for c in channels.values()} == {"json"}
    assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
    names = {topic: summary.schemas[c.schema_id].name for topic, c in channels.items()}
    # Foxglove picks its image panel by this schema name.
    assert names["/vrmi/video"] == "foxglove.CompressedImage"
    assert names["/vrmi/mesh"] == "vrmi.Blob"
    assert all(json.loads(s.data)["type"] == "object" for s in summary.schemas.values())


def test_exception_in_with_leaves_nothing_at_path(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    with pytest.raises(RuntimeError, match="boom"):
        with SessionWriter(path, make_header(), flush_every=100) as w:
            for frame in FRAMES[:4]:
                w.write_pose(frame)
            raise RuntimeError("boom")
    assert not path.exists()
    # abort() flushes, so the kept .partial holds every frame written before the error.
    partial = open_session(tmp_path / "s.mcap.partial", allow_incomplete=True)
    assert [f.index for f in partial.frames] == [0, 1, 2, 3]
    assert not partial.complete


def test_rewrite_replaces_an_old_session(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    write(path, FRAMES)
    write(path, FRAMES[:2])
    assert len(open_session(path)) == 2


def test_unwritable_path_fails_at_open(tmp_path: Path) -> None:
    blocker = tmp_path / "file.txt"
    blocker.write_text("not a folder")
    with pytest.raises(SessionError, match=r"file.txt/s.mcap: cannot write .*Not a directory"):
        SessionWriter(blocker / "s.mcap", make_header())
    with pytest.raises(SessionError, match="it is a directory"):
        SessionWriter(tmp_path, make_header())
    assert issubclass(SessionError, VrmiError)


@pytest.mark.parametrize("content, why", [
    (None, "no such file"),
    (b"", "the file is empty"),
    (b"\x89MCA", "truncated inside the MCAP magic"),
    (b"frame,x,y\n0,1,2\n", "not an MCAP file"),
    (np.random.default_rng(0).bytes(4096), "not an MCAP file"),
])
def test_non_sessions_are_named_with_the_cause(tmp_path: Path, content: bytes | None,
                                               why: str) -> None:
    path = tmp_path / "x.mcap"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(SessionError) as err:
        open_session(path, allow_incomplete=True)
    assert str(err.value) == f"{path}: not a vrmi session ({why})"


def test_mcap_without_vrmi_header_is_rejected(tmp_path: Path) -> None:
    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        channel = w.register_channel("/imu", "json", 0)
        w.add_message(channel, log_time=0, data=b"{}", publish_time=0)
        w.finish()
    with pytest.raises(SessionError, match=r"not a vrmi session \(the first message is on /imu"):
        open_session(path)


def write_with_format(path: Path, fmt: str, drop: tuple[str, ...] = (), **fields: str) -> None:
    """A session holding only a header of format fmt, with fields set, those in drop left out."""
    message = codec.header_to_json(make_header()) | {"format": fmt} | fields
    for field in drop:
        del message[field]
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema("vrmi.SessionHeader", "jsonschema",
                                   json.dumps(codec.HEADER_SCHEMA).encode())
        channel = w.register_channel("/vrmi/header", "json", schema)
        w.add_message(channel, log_time=0, data=json.dumps(message).encode(), publish_time=0)
        w.finish()


def test_unknown_major_version_is_rejected_minor_accepted(tmp_path: Path) -> None:
    write_with_format(tmp_path / "v2.mcap", "vrmi.session/2")
    with pytest.raises(SessionError, match=r"v2.mcap: not a vrmi session \(unsupported format "
                                           r"vrmi.session/2"):
        open_session(tmp_path / "v2.mcap")
    write_with_format(tmp_path / "v1_9.mcap", "vrmi.session/1.9")
    assert open_session(tmp_path / "v1_9.mcap").header.side == "left"


def test_version_1_0_header_without_kind_is_a_hand_header(tmp_path: Path) -> None:
    write_with_format(tmp_path / "v1_0.mcap", "vrmi.session/1", drop=("kind",))
    header = open_session(tmp_path / "v1_0.mcap").hand_header()
    assert (header.side, header.joint_names) == ("left", make_header().joint_names)


def test_mesh_only_session_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "scan.mcap"
    header = MeshSessionHeader(intrinsics=make_header().intrinsics, source_fps=15.0)
    with SessionWriter(path, header) as w:
        with pytest.raises(SessionError, match=r"scan.mcap: a mesh-only session holds no poses"):
            w.write_pose(FRAMES[0])
        w.write_blob("/vrmi/mesh", 0.5, b"drc", {"format": "draco", "frame": 0})
        w.write_summary({"meshed": 1})
    s = open_session(path)
    assert s.header == header and len(s) == 0 and s.quats.shape == (0, 0, 4)
    assert s.blobs("/vrmi/mesh") == [(0.5, {"format": "draco", "frame": 0}, b"drc")]
    assert s.summary == {"meshed": 1}
    with pytest.raises(SessionError, match=r"scan.mcap: a mesh-only session .*no hand model"):
        s.hand_header()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    names = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert names["/vrmi/header"] == "vrmi.MeshSessionHeader"


def test_unknown_header_kind_is_damage(tmp_path: Path) -> None:
    write_with_format(tmp_path / "k.mcap", "vrmi.session/1.1", kind="imu!")
    with pytest.raises(SessionError, match=r"damaged /vrmi/header message .*header kind 'imu!'"):
        open_session(tmp_path / "k.mcap")


def test_truncated_header_is_not_a_session(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    write(path, FRAMES)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:40])
    with pytest.raises(SessionError, match=r"cut.mcap: not a vrmi session \(cut off before the "
                                           r"/vrmi/header"):
        open_session(cut, allow_incomplete=True)


def test_truncated_file_needs_allow_incomplete(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    write(path, [make_frame(i) for i in range(40)], flush_every=10)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(SessionError, match=r"cut.mcap: incomplete session \(it ends in the middle"):
        open_session(cut)
    s = open_session(cut, allow_incomplete=True)
    assert not s.complete and 10 <= len(s) < 40
    for i, frame in enumerate(s.frames):
        assert_frames_equal(frame, make_frame(i))


def test_crashed_writer_leaves_frames_readable(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    crash = tmp_path / "crash.mcap"
    with SessionWriter(path, make_header(), flush_every=3) as w:
        for i in range(8):
            w.write_blob("/vrmi/video", i / 30, bytes([i]), {"index": i, "format": "jpeg"})
            w.write_pose(make_frame(i))
            if i == 6:
                shutil.copy(w.partial_path, crash)
    with pytest.raises(SessionError, match=r"crash.mcap: incomplete session \(it ends without "
                                           r"the MCAP footer.*6 frames are readable"):
        open_session(crash)
    s = open_session(crash, allow_incomplete=True)
    assert [f.index for f in s.frames] == list(range(6))
    assert [data for _, _, data in s.blobs("/vrmi/video")] == [bytes([i]) for i in range(6)]
    assert s.header.intrinsics == make_header().intrinsics
    assert isinstance(s, Session) and len(open_session(path)) == 8


def test_writer_refuses_frames_that_break_the_contract(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    bad_shape = PoseFrame(1, 0.1, True, 0.9, quats=np.zeros((J + 1, 4)))
    untracked_with_pose = PoseFrame(1, 0.1, False, 0.0, translation=np.zeros(3))
    nan_pose = PoseFrame(1, 0.1, True, 0.9, translation=np.array([0.0, np.nan, 0.0]))
    with SessionWriter(path, make_header()) as w:
        w.write_pose(make_frame(0))
        for frame, why in [(make_frame(0), "indices must increase"),
                           (PoseFrame(1, -1.0, False, 0.0), "times must not decrease"),
                           (bad_shape, r"quats: expected shape \(5, 4\)"),
                           (untracked_with_pose, "tracked is False but pose fields are set"),
                           (nan_pose, "NaN")]:
            with pytest.raises(SessionError, match=why):
                w.write_pose(frame)
        with pytest.raises(SessionError, match="reserved"):
            w.write_blob("/vrmi/pose", 0.0, b"", {})
        w.write_summary({})
        with pytest.raises(SessionError, match="already written"):
            w.write_summary({})
    assert [f.index for f in open_session(path).frames] == [0]
    with pytest.raises(SessionError, match="closed"):
        w.write_pose(make_frame(1))
    assert os.listdir(tmp_path) == ["s.mcap"]


def test_sessions_are_readable_by_their_owner_only(tmp_path: Path) -> None:
    """Health data: the .partial is made 0600 (even over an older one of another mode), and so
    is the session it becomes."""
    path = tmp_path / "s.mcap"
    old = tmp_path / "s.mcap.partial"
    old.write_bytes(b"an earlier run's leftovers")
    old.chmod(0o644)
    with SessionWriter(path, make_header()) as w:
        w.write_pose(make_frame(0))
        assert stat.S_IMODE(w.partial_path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and not old.exists()


def test_process_leaves_no_partial_when_writing_fails(tmp_path: Path) -> None:
    """`vrmi process`'s write_session: a failure half way (a report JSON cannot hold) leaves
    neither the session nor its .partial."""
    from types import SimpleNamespace

    from vrmi.pipeline.offline import write_session

    path = tmp_path / "s.mcap"
    track = SimpleNamespace(header=make_header(), frames=FRAMES, video_jpegs=[], second=None)
    with pytest.raises(SessionError, match="cannot store the summary"):
        write_session(path, track, None, {"not json": object()})  # type: ignore[arg-type]
    assert list(tmp_path.iterdir()) == []
