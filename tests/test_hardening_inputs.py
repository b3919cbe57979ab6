"""Hostile files given to vrmi's readers: session files (MCAP), intrinsics (JSON, XML) and
images. Each is refused with one error naming the file and the cause, within bounded memory
(docs/limits.md; the limits are vrmi.limits)."""

from __future__ import annotations

import json
import struct
import tracemalloc
import zlib
from collections.abc import Callable
from pathlib import Path

import cv2
import lz4.frame
import numpy as np
import pytest
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Statistics

from test_recording import J, make_frame, make_header  # noqa: I001  (tests/ is on the path)
from vrmi import limits
from vrmi.capture import load_intrinsics, open_source
from vrmi.errors import VrmiError
from vrmi.recording import SessionError, SessionWriter, codec, open_session
from vrmi.records import PoseFrame
from vrmi.texture.photos import load_photo, texture_from_photos

MAGIC = b"\x89MCAP0\r\n"
MIB = 1 << 20


# --- Session files crafted record by record ---------------------------------------------

def record(r: Header | Channel | Message | Chunk | DataEnd | Footer | Statistics) -> bytes:
    builder = RecordBuilder()
    r.write(builder)
    return builder.end()


def channel(cid: int, topic: str) -> bytes:
    return record(Channel(id=cid, topic=topic, message_encoding="json", metadata={}, schema_id=0))


def message(cid: int, data: bytes, t_ns: int = 0, sequence: int = 0) -> bytes:
    return record(Message(channel_id=cid, log_time=t_ns, publish_time=t_ns, data=data,
                          sequence=sequence))


HEADER = channel(1, "/vrmi/header") + message(1, codec.dumps(codec.header_to_json(make_header())))
POSE = channel(2, "/vrmi/pose")


def pose_json(i: int = 1, **fields: object) -> bytes:
    """A good pose message of frame i with fields replaced (as raw JSON text, if bytes)."""
    value = codec.frame_to_json(make_frame(i), J) | fields
    return codec.dumps(value)


def session(path: Path, *data: bytes, summary: bytes = b"") -> Path:
    """A complete MCAP file: the vrmi header, then data (records), DataEnd, a summary section."""
    body = MAGIC + record(Header(profile="", library="test")) + HEADER + b"".join(data)
    path.write_bytes(body + record(DataEnd(data_section_crc=0)) + summary
                     + record(Footer(summary_start=0, summary_offset_start=0, summary_crc=0)) + MAGIC)
    return path


def chunk(compression: str, data: bytes, declared: int | None = None) -> bytes:
    return record(Chunk(compression=compression, data=data, message_start_time=0,
                        message_end_time=0, uncompressed_crc=0,
                        uncompressed_size=len(data) if declared is None else declared))


def zeros_zstd(n: int) -> bytes:
    """n bytes: one record of an unknown opcode, zero-filled; zstd, compressed in pieces so the
    test never holds them."""
    c = zstandard.ZstdCompressor().compressobj()
    out = [c.compress(struct.pack("<BQ", 0x80, n - 9))]
    out += [c.compress(bytes(MIB)) for _ in range((n - 9) // MIB)]
    out += [c.compress(bytes((n - 9) % MIB)), c.flush()]
    return b"".join(out)


def zeros_lz4(n: int) -> bytes:
    c = lz4.frame.LZ4FrameCompressor()
    out = [c.begin(), c.compress(struct.pack("<BQ", 0x80, n - 9))]
    out += [c.compress(bytes(MIB)) for _ in range((n - 9) // MIB)]
    out += [c.compress(bytes((n - 9) % MIB)), c.flush()]
    return b"".join(out)


def peak_mib(call: Callable[[], object]) -> float:
    """The Python memory call allocates at its peak (bytes objects included), MiB."""
    tracemalloc.start()
    try:
        call()
    except VrmiError:
        pass
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return peak / MIB


def refused(path: Path, why: str, allow_incomplete: bool = False) -> None:
    with pytest.raises(SessionError) as err:
        open_session(path, allow_incomplete=allow_incomplete)
    assert str(err.value).startswith(f"{path}: ") and why in str(err.value), str(err.value)


def test_a_crafted_session_reads(tmp_path: Path) -> None:
    """The crafting above makes sessions the reader takes, so each refusal below is the
    hostile part's."""
    s = open_session(session(tmp_path / "s.mcap", POSE, message(2, pose_json(1))))
    assert s.complete and [f.index for f in s.frames] == [1]


def test_zstd_bomb_declared_huge_is_refused_before_decompressing(tmp_path: Path) -> None:
    n = limits.MAX_CHUNK_BYTES + MIB
    path = session(tmp_path / "bomb.mcap", chunk("zstd", zeros_zstd(n), declared=n))
    assert path.stat().st_size < 64 * 1024
    refused(path, f"declares {n} bytes uncompressed, more than the {limits.MAX_CHUNK_BYTES}")
    refused(path, "damaged session", allow_incomplete=True)
    assert peak_mib(lambda: open_session(path)) < 8


@pytest.mark.parametrize("compression, make", [("zstd", zeros_zstd), ("lz4", zeros_lz4)])
def test_chunk_expanding_past_its_declared_size_stops_there(tmp_path: Path, compression: str,
                                                            make: Callable[[int], bytes]) -> None:
    path = session(tmp_path / "lie.mcap", chunk(compression, make(64 * MIB), declared=4096))
    refused(path, "a chunk decompresses to other than the 4096 bytes it declares")
    assert peak_mib(lambda: open_session(path)) < 8


def test_chunks_together_expand_at_most_max_expansion_times(tmp_path: Path) -> None:
    piece = chunk("zstd", zeros_zstd(16 * MIB), declared=16 * MIB)
    n = limits.MAX_CHUNK_BYTES // (16 * MIB) + 2
    path = session(tmp_path / "many.mcap", *[piece] * n)
    refused(path, f"its chunks decompress to more than {limits.MAX_EXPANSION} times the file's")


def test_record_longer_than_a_chunk_may_be_is_refused_unread(tmp_path: Path) -> None:
    path = tmp_path / "long.mcap"
    n = limits.MAX_CHUNK_BYTES + MIB
    with open(path, "wb") as f:
        f.write(MAGIC + HEADER + struct.pack("<BQ", Opcode.CHUNK, n))
        f.truncate(f.tell() + n + 64)  # sparse: no disk used
    refused(path, f"a record of {n} bytes after byte")
    assert peak_mib(lambda: open_session(path)) < 8


def test_attachments_and_summary_records_are_skipped_in_bounded_memory(tmp_path: Path) -> None:
    stats = record(Statistics(message_count=0, schema_count=0, channel_count=0,
                              attachment_count=0, metadata_count=0, chunk_count=0,
                              message_start_time=0, message_end_time=0,
                              channel_message_counts={i: 1 for i in range(60_000)}))
    path = tmp_path / "attached.mcap"
    session(path, POSE, message(2, pose_json(1)), summary=stats * 20)
    data = path.read_bytes()
    head = len(MAGIC) + len(record(Header(profile="", library="test"))) + len(HEADER)
    size = 48 * MIB
    attachment = struct.pack("<BQQQ", Opcode.ATTACHMENT, 8 + 8 + 4 + 4 + 8 + size + 4, 0, 0) + \
        struct.pack("<I", 0) + struct.pack("<I", 0) + struct.pack("<Q", size)
    with open(path, "wb") as f:
        f.write(data[:head] + attachment)
        f.seek(size, 1)  # the attachment's data: sparse zeros
        f.write(b"\0" * 4 + data[head:])
    s = open_session(path)
    assert s.complete and len(s) == 1
    assert peak_mib(lambda: open_session(path)) < 8


def test_more_channels_than_the_limit_is_damage(tmp_path: Path) -> None:
    channels = b"".join(channel(10 + i, f"/c{i}") for i in range(limits.MAX_CHANNELS))
    refused(session(tmp_path / "c.mcap", channels), f"more than {limits.MAX_CHANNELS} channels")
    long_topic = channel(3, "/" + "x" * limits.MAX_TOPIC_CHARS)
    refused(session(tmp_path / "t.mcap", long_topic), f"more than {limits.MAX_TOPIC_CHARS}")


def test_record_cut_off_inside_a_chunk_is_damage(tmp_path: Path) -> None:
    inner = POSE + message(2, pose_json(1))
    path = session(tmp_path / "cut.mcap", chunk("", inner[:-5]))
    refused(path, "a record cut off inside a chunk")
    # With allow_incomplete the reader keeps what came before the damage: the header.
    assert len(open_session(path, allow_incomplete=True)) == 0


def test_more_frames_than_the_limit_is_damage(tmp_path: Path) -> None:
    frame = b'{"index":%d,"time_s":0,"tracked":false,"confidence":0}'
    records = b"".join(message(2, frame % i) for i in range(limits.MAX_FRAMES + 1))
    path = session(tmp_path / "frames.mcap", POSE, chunk("zstd", zstandard.compress(records),
                                                        declared=len(records)))
    refused(path, f"more than {limits.MAX_FRAMES} frames")


# --- JSON inside a session ---------------------------------------------------------------

NESTED = b"[" * 20_000 + b"]" * 20_000  # past Python's parser's own recursion limit


@pytest.mark.parametrize("data, why", [
    (pose_json().replace(b'"confidence":0.51', b'"confidence":NaN'), "NaN is not a JSON number"),
    (pose_json().replace(b'"confidence":0.51', b'"confidence":Infinity'), "Infinity"),
    (pose_json().replace(b'"confidence":0.51', b'"confidence":1e999'), "out of range"),
    (pose_json().replace(b'"quats":[', b'"quats":[' + NESTED + b","), "nested more than"),
    (b'{"a":' + b"[" * 900 + b"]" * 900 + b"}", "nested more than"),
    (pose_json(index="1"), "index: expected an integer"),
    (pose_json(index=True), "index: expected an integer"),
    (pose_json(index=2**64), "beyond 64 bits"),
    (pose_json(index=1.5), "index: expected an integer"),
    (pose_json(tracked=1), "tracked: expected true or false"),
    (pose_json(confidence=True), "confidence: expected a number"),
    (pose_json(time_s=-1.0), "time_s: expected a number in [0"),
    (pose_json(quats=[["1", 0, 0, 0]] * J), "quats: expected 5x4 finite numbers"),
    (pose_json(quats=[[0, 0, 0, 1]] * 2000), "quats: expected 5x4 finite numbers, got a list of"),
    (pose_json(keypoints2d=[[0, 0]] * 20), "keypoints2d: expected 21x2"),
    (pose_json(tracked=False), "tracked is False but pose fields are set"),
    (b"[1, 2]", "not a JSON object"),
    (b"x" * (limits.MAX_POSE_MESSAGE_BYTES + 1), "bytes of JSON, more than"),
])
def test_bad_pose_messages_are_damage_naming_the_file(tmp_path: Path, data: bytes, why: str) -> None:
    path = session(tmp_path / "p.mcap", POSE, message(2, data, t_ns=33_000_000))
    refused(path, "damaged /vrmi/pose message at 0.033 s")
    refused(path, why)


def header_json(**fields: object) -> bytes:
    return codec.dumps(codec.header_to_json(make_header()) | fields)


@pytest.mark.parametrize("fields, why", [
    ({"joint_names": [f"j{i}" for i in range(limits.MAX_JOINTS + 1)]}, "joint_names: expected a list"),
    ({"joint_names": ["j" * (limits.MAX_NAME_CHARS + 1)] + [f"j{i}" for i in range(1, J)]},
     "joint name: expected a string"),
    ({"joint_names": ["j0", "j0", "j2", "j3", "j4"]}, "the same name twice"),
    ({"joint_names": [1, 2, 3, 4, 5]}, "joint name: expected a string"),
    ({"parents": [-1, 0, 1, 4, 0]}, "parents[3]: expected an integer in [-1, 2]"),
    ({"parents": [-1, 0, 1]}, "parents: expected a list of 5 to 5"),
    ({"side": "up"}, "side: expected one of right, left"),
    ({"hand_model": "x" * 10_000}, "hand_model: expected a string of 1 to"),
    ({"source_fps": "30"}, "source_fps: expected a number"),
    ({"source_fps": True}, "source_fps: expected a number"),
    ({"source_fps": 1e9}, "source_fps: expected a number in [0, 1000]"),
    ({"betas": [0.0] * (limits.MAX_BETAS + 1)}, "betas: expected a list"),
    ({"betas": [[0.0]]}, "betas: expected 1 finite numbers"),
    ({"scale": None}, "scale: expected a number"),
    ({"intrinsics": []}, "intrinsics: expected an object"),
    ({"intrinsics": codec.header_to_json(make_header())["intrinsics"] | {"width": 10**6}},
     "intrinsics.width: expected an integer in [1, 65535]"),
    ({"intrinsics": codec.header_to_json(make_header())["intrinsics"] | {"cx": 1000}},
     "principal point"),
])
def test_bad_header_fields_are_damage(tmp_path: Path, fields: dict, why: str) -> None:
    path = tmp_path / "h.mcap"
    body = MAGIC + channel(1, "/vrmi/header") + message(1, header_json(**fields))
    path.write_bytes(body + record(DataEnd(data_section_crc=0))
                     + record(Footer(summary_start=0, summary_offset_start=0, summary_crc=0)) + MAGIC)
    refused(path, "damaged /vrmi/header message")
    refused(path, why)


def test_bad_blob_and_summary_messages_are_damage(tmp_path: Path) -> None:
    blob = codec.blob_to_json(0.0, b"abc", {"format": "png"})
    deep: dict = {}
    for _ in range(40):
        deep = {"a": deep}
    cases = [(codec.dumps(blob).replace(b'"format":"png"}', b'"format":NaN}'), "NaN"),
             (codec.dumps(blob | {"meta": deep}), "nested more than"),
             (codec.dumps(blob | {"data": 5}), "data: expected a base64 string"),
             (codec.dumps(blob | {"time_s": "0"}), "time_s: expected a number")]
    for i, (data, why) in enumerate(cases):
        path = session(tmp_path / f"b{i}.mcap", channel(3, "/vrmi/texture"), message(3, data))
        with pytest.raises(SessionError, match=rf"b{i}.mcap: damaged /vrmi/texture message"
                                               rf".*{why}"):
            open_session(path).blobs("/vrmi/texture")
    path = session(tmp_path / "sum.mcap", channel(4, "/vrmi/summary"),
                   message(4, codec.dumps(deep)))
    refused(path, "damaged /vrmi/summary message")


def test_writer_refuses_what_the_reader_would(tmp_path: Path) -> None:
    deep: dict = {}
    for _ in range(40):
        deep = {"a": deep}
    path = tmp_path / "w.mcap"
    header = make_header()
    too_many = type(header)(**{**header.__dict__, "joint_names": tuple(f"j{i}" for i in range(100)),
                               "parents": np.arange(-1, 99)})
    with pytest.raises(SessionError, match="cannot store the header .*joint_names"):
        SessionWriter(path, too_many)
    with SessionWriter(path, header) as w:
        with pytest.raises(SessionError, match="nested more than"):
            w.write_summary(deep)
        with pytest.raises(SessionError, match="nested more than"):
            w.write_blob("/vrmi/x", 0.0, b"", {"deep": deep})
        with pytest.raises(SessionError, match="expected a time of 0 to"):
            w.write_pose(PoseFrame(0, 1e12, False, 0.0))
        with pytest.raises(SessionError, match="longer than"):
            w.write_blob("/" + "x" * limits.MAX_TOPIC_CHARS, 0.0, b"", {})
    assert len(open_session(path)) == 0


# --- Intrinsics ---------------------------------------------------------------------------

@pytest.mark.parametrize("content, cause", [
    ('{"fx": NaN, "fy": 500, "cx": 320, "cy": 240}', "NaN is not a JSON number"),
    ('{"fx": Infinity, "fy": 500, "cx": 320, "cy": 240}', "Infinity is not a JSON number"),
    ('{"fx": 1e999, "fy": 500, "cx": 320, "cy": 240}', "out of range"),
    ('{"fx": 1e300, "fy": 500, "cx": 320, "cy": 240}', "focal lengths must be positive"),
    ('{"fx": "500", "fy": 500, "cx": 320, "cy": 240}', "fx: expected a number"),
    ('{"fx": true, "fy": 500, "cx": 320, "cy": 240}', "fx: expected a number"),
    ('{"fx": [500], "fy": 500, "cx": 320, "cy": 240}', "fx: expected a number"),
    ('{"fx": 5, "fy": 5, "cx": 1, "cy": 1, "width": "640", "height": 480}', "width: expected an integer"),
    ('{"fx": 5, "fy": 5, "cx": 1, "cy": 1, "width": 1e20, "height": 480}', "width: expected an integer"),
    ('{"K": [[600, 0, 300], [0, 600, 200], [0, 0, "1"]]}', "K: expected 3x3 finite numbers"),
    ('{"K": [600, 0, 300, 0, 600, 200, 0, 0, 1]}', "K: expected 3x3 finite numbers"),
    ('{"intrinsic_matrix": [[600]]}', "intrinsic_matrix: expected 9 finite numbers"),
    ('[1, 2, 3]', "expected a JSON object"),
    ('{"K": ' + "[" * 100_000 + "]" * 100_000 + "}", "values"),
    ('{"K": ' + "[" * 900 + "]" * 900 + "}", "nested more than"),
    ('{"fx": 5, "pad": "' + "x" * limits.MAX_INTRINSICS_FILE_BYTES + '"}', "larger than"),
])
def test_hostile_intrinsics_name_the_file_and_cause(tmp_path: Path, content: str, cause: str) -> None:
    p = tmp_path / "k.json"
    p.write_text(content)
    with pytest.raises(VrmiError, match=cause) as e:
        load_intrinsics(p, 640, 480)
    assert str(e.value).startswith(f"{p}: ")


def test_intrinsics_xml_entity_bomb_is_refused(tmp_path: Path) -> None:
    entities = "".join(f'<!ENTITY e{i} "{f"&e{i - 1};" * 10}">' for i in range(1, 10))
    p = tmp_path / "k.xml"
    p.write_text(f'<?xml version="1.0"?><!DOCTYPE d [<!ENTITY e0 "x">{entities}]>'
                 f"<depth><focal_length_x>&e9;</focal_length_x></depth>")
    with pytest.raises(VrmiError, match=r"k.xml: bad intrinsics"):
        load_intrinsics(p, 640, 480)


# --- Images --------------------------------------------------------------------------------

def png(path: Path, width: int, height: int, rows: int | None = None) -> Path:
    """A PNG of zeros declaring width x height, its rows compressed in pieces (a bomb: a few
    hundred kB that decode to width * height * 3 bytes); rows: how many rows it holds."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    c, row = zlib.compressobj(9), bytes(1 + 3 * width)
    idat = b"".join(c.compress(row) for _ in range(height if rows is None else rows)) + c.flush()
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height,
                                                                      8, 2, 0, 0, 0))
                     + chunk(b"IDAT", idat) + chunk(b"IEND", b""))
    return path


def test_image_declaring_too_many_pixels_is_refused_before_decoding(tmp_path: Path) -> None:
    bomb = png(tmp_path / "bomb.png", 10_000, 9_000)
    assert bomb.stat().st_size < MIB
    with pytest.raises(VrmiError, match=r"bomb.png: image too large \(10000x9000; at most"):
        load_photo(bomb)
    assert peak_mib(lambda: load_photo(bomb)) < 16
    huge = png(tmp_path / "huge.png", 100_000, 100_000, rows=1)
    with pytest.raises(VrmiError, match=r"huge.png: image too large"):
        load_photo(huge)


def test_image_folder_with_a_bomb_is_refused_before_decoding(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "0.png"), np.zeros((8, 8, 3), np.uint8))
    png(tmp_path / "1.png", 10_000, 9_000)
    frames = iter(open_source(tmp_path))
    next(frames)
    with pytest.raises(VrmiError, match=r"1.png: image too large"):
        next(frames)


def test_cut_off_photo_is_refused(tmp_path: Path) -> None:
    image = np.random.default_rng(0).integers(0, 255, (300, 400, 3), np.uint8)
    for ext in ("jpg", "png"):
        ok, data = cv2.imencode(f".{ext}", image)
        p = tmp_path / f"cut.{ext}"
        p.write_bytes(data.tobytes()[: len(data) // 2])
        with pytest.raises(VrmiError, match=rf"cut.{ext}: damaged image"):
            load_photo(p)
        p.write_bytes(data.tobytes())
        assert load_photo(p).shape == (300, 400, 3)


@pytest.mark.parametrize("content, why", [
    (None, "no such file"),
    (b"", "not an image"),
    (b"GIF89a" + b"\0" * 10, "not an image"),
    (b"not an image at all", "not an image"),
])
def test_non_images_name_the_file(tmp_path: Path, content: bytes | None, why: str) -> None:
    p = tmp_path / "x.jpg"
    if content is not None:
        p.write_bytes(content)
    with pytest.raises(VrmiError, match=rf"x.jpg: {why}"):
        load_photo(p)


def test_one_pixel_photo_is_refused_as_too_small(tmp_path: Path) -> None:
    p = tmp_path / "dot.png"
    cv2.imwrite(str(p), np.zeros((1, 1, 3), np.uint8))
    dot = load_photo(p)
    with pytest.raises(VrmiError, match=r"dot.png: image too small \(1x1"):
        texture_from_photos(dot, dot, (str(p), str(p)))


def test_json_limits_hold_where_every_reader_parses() -> None:
    assert limits.load_json(b'{"a": [1, 2.5, null]}', 100) == {"a": [1, 2.5, None]}
    for bad in (b"NaN", b"-Infinity", b"1e400", b"1" * 30, b"[" * 40 + b"]" * 40):
        with pytest.raises(ValueError):
            limits.load_json(bad, 1000)
    assert json.loads(b"NaN") != json.loads(b"NaN")  # what Python's own parser lets through
