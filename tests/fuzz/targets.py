"""The fuzz targets: one function per decoder that takes bytes from outside, fed one input.

Each target hands its input to the real decoder (no stand-ins) and returns; harness.check holds
it to the contract: it returns or raises one of `Target.allowed` (the project's own errors),
never anything else, within a time and memory bound. Targets that drive state (a room) also
assert what must hold after every message, so a bad input that leaves the relay unusable
fails as surely as one that raises.

Raw targets take the bytes as they arrive (a wire message, a file). Structured targets read
their input as a little program (Reader): a room's sequence of patient and doctor messages,
uploads whose chunks carry the right SHA-256s, a session whose MCAP container is sound but
whose JSON payloads are fuzzed. A blind mutator seldom gets past a hash or a CRC, so without
these the handlers behind them would never be reached.
"""

from __future__ import annotations

import atexit
import hashlib
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from mcap.writer import CompressionType, Writer

from vrmi.capture import load_intrinsics
from vrmi.errors import VrmiError
from vrmi.pipeline.transmission import texture_from_file
from vrmi.pipeline.upload import prepare_upload
from vrmi.reconstruct import sources
from vrmi.reconstruct.stereo import StereoCalibration
from vrmi.recording import SessionError, codec, open_session
from vrmi.streaming import wire
from vrmi.streaming.errors import WireError
from vrmi.streaming.registry import Registry
from vrmi.streaming.rooms import Room
from vrmi.texture.photos import load_photo

# What a decoder may raise on bad input: the project's own errors. WireError is a ValueError
# (bad bytes are bad input), not a VrmiError, and is the wire's one error.
PROJECT_ERRORS: tuple[type[Exception], ...] = (VrmiError, WireError)


class Reader:
    """Values read off a fuzz input in order, zeros once it runs out (as libFuzzer's
    FuzzedDataProvider does), so every input, even empty, is a valid program."""

    def __init__(self, data: bytes) -> None:
        self._data, self._pos = bytes(data), 0

    def left(self) -> int:
        return len(self._data) - self._pos

    def take(self, n: int) -> bytes:
        out = self._data[self._pos:self._pos + n]
        self._pos += len(out)
        return out

    def u8(self) -> int:
        return self.int(1)

    def u16(self) -> int:
        return self.int(2)

    def int(self, size: int) -> int:
        return int.from_bytes(self.take(size).ljust(size, b"\0"), "little")

    def choice(self, options: tuple):
        return options[self.u8() % len(options)]

    def rest(self) -> bytes:
        return self.take(self.left())


def _scratch_dir() -> Path:
    """One folder per process for the files that file-reading decoders are given."""
    global _SCRATCH
    if _SCRATCH is None:
        _SCRATCH = Path(tempfile.mkdtemp(prefix="vrmi-fuzz-"))
        atexit.register(shutil.rmtree, _SCRATCH, True)
    return _SCRATCH


_SCRATCH: Path | None = None


def _scratch(name: str, data: bytes) -> Path:
    path = _scratch_dir() / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


# --- The wire format (streaming/wire.py) -------------------------------------------------

def _decode_message(message: bytes) -> None:
    """Any message as the relay takes it: its type, then that type's decoder."""
    decoders = {wire.POSE: wire.decode_pose, wire.CHUNK: wire.decode_chunk,
                wire.CONTROL: wire.decode_control}
    decoders[wire.message_type(message)](message)


def wire_stream(data: bytes) -> None:
    """A QUIC stream's length-prefixed messages, arriving in pieces of the first byte's size."""
    r = Reader(data)
    step, body = r.u8() + 1, r.rest()
    decoder = wire.StreamDecoder()
    for i in range(0, len(body), step):
        for message in decoder.feed(body[i:i + step]):
            _decode_message(message)


# --- The relay's rooms (streaming/rooms.py), driven without sockets --------------------------

ROOM_MEMORY = 1 << 20  # small, so that offers past the relay's budget come within a short input
# What a hello's stream fields may be, beyond the right ones: wrong types, empty, huge.
_ODD_VALUES = ("anny", "mano", "", 30.0, 0, -1, 1e308, None, True, [], {}, [1, 2], {"a": [1]}, "x" * 512)


class _Connection:
    """A patient's connection as a room holds it: compared, and closed when replaced."""

    async def close(self, *, code: int = 1000, message: bytes = b"") -> None:
        return None


def _hello(r: Reader) -> bytes | None:
    """A hello of up to 255 joints with names as long as the input says, odd field types."""
    n, width, n_moving, flags = r.u8(), r.u8(), r.u8(), r.u8()
    names: list = [f"{i:0{width}d}" for i in range(n)]
    moving: list = list(range(min(n_moving, n)))
    if flags & 1:
        moving.append(n)  # one past the last joint
    if flags & 2:
        names.append(r.choice(_ODD_VALUES))
    stream = {"hand_model": r.choice(_ODD_VALUES), "side": r.choice(("right", "left", "up", 1)),
              "joint_names": names, "moving": moving, "fps": r.choice(_ODD_VALUES)}
    if flags & 4:
        del stream[r.choice(tuple(stream))]
    try:
        return wire.encode_control({"kind": "hello", "stream": stream})
    except WireError:
        return None  # over a control message's limit: no patient could send it


def _upload(room: Room, r: Reader) -> list[bytes]:
    """An offer and its chunks with correct hashes; the flags lie about the whole blob's hash
    or size, reverse or cut off the chunks."""
    name = r.choice(tuple(wire.BLOB_KINDS))
    flags, repeat = r.u8(), r.u8() % 8 + 1
    data = r.take(r.u16()) * repeat  # a few input bytes make a blob of several chunks
    digest = hashlib.sha256(data).digest()
    if flags & 1:  # chunks that each match their hash, a whole that does not match its name
        digest = hashlib.sha256(digest).digest()
    offer = {"kind": "offer", "blob": name, "size": len(data) + (flags >> 1 & 1), "sha256": digest.hex()}
    replies = room.on_patient_message(wire.encode_control(offer))
    chunks = [c[:16] + digest + c[48:] for c in wire.split_blob(name, data)]
    if flags & 4:
        chunks.reverse()
    if flags & 8:
        chunks.pop()
    for chunk in chunks:
        replies += room.on_patient_message(chunk)
    return replies


def _check_room(room: Room, replies: list[bytes]) -> None:
    """What must hold after every message, whatever it was."""
    for reply in replies:
        wire.decode_control(reply)  # the patient can read every answer
    try:
        room.state_message()
    except WireError as e:  # every doctor's join and every patient's reconnect would fail
        raise AssertionError(f"the room's state message cannot be sent: {e}") from None
    memory = room.memory
    assert 0 <= memory.used <= memory.limit, f"blob memory {memory.used} of {memory.limit}"
    for name, blob in room.blobs.items():
        assert hashlib.sha256(blob.data).hexdigest() == blob.digest, f"stored {name} != its SHA-256"


def room(data: bytes) -> None:
    """A room fed the input's patient and doctor messages, reconnects and uploads; when it is
    closed, every byte of blob memory it reserved is given back."""
    registry = Registry(blob_memory=ROOM_MEMORY)
    room = registry.create_room()[0]
    room.attach_patient(_Connection())
    doctors = [room.join()]
    r = Reader(data)
    while r.left():
        op, replies = r.u8() % 8, []
        if op == 0:
            replies = room.on_patient_message(r.take(r.u16()))
        elif op == 1:
            replies = room.on_doctor_message(r.take(r.u16()))
        elif op == 2 and (hello := _hello(r)) is not None:
            replies = room.on_patient_message(hello)
        elif op == 3:
            replies = _upload(room, r)
        elif op == 4:
            room.attach_patient(_Connection())  # a reconnect replaces the patient's connection
        elif op == 5 and room.patient is not None:
            room.detach_patient(room.patient)
        elif op == 6:
            room.drop_idle_partials(-1.0)  # the patient went away from its uploads
        elif op == 7:
            doctors.append(room.join())
        _check_room(room, replies)
    for v in doctors:
        room.leave(v)
    registry.close_room(room)
    assert registry.blob_memory.used == 0, f"{registry.blob_memory.used} bytes never given back"


def room_control(data: bytes) -> None:
    """The input as a control message's JSON, sent by the patient (as its first message, as
    QUIC's login step reads it, and later) and by a doctor."""
    registry = Registry(blob_memory=ROOM_MEMORY)
    room = registry.create_room()[0]
    message = bytes([wire.VERSION, wire.CONTROL]) + data
    _check_room(room, room.on_patient_message(message))
    room.attach_patient(_Connection())
    _check_room(room, room.on_patient_message(message))
    _check_room(room, room.on_doctor_message(message))
    room.join()


# --- Session files (recording/) and the upload made of one (pipeline/upload.py) ---------------

_TOPICS = (codec.HEADER_TOPIC, codec.POSE_TOPIC, codec.SUMMARY_TOPIC, "/vrmi/texture",
           "/vrmi/texture_confidence", "/vrmi/texture_keyframe", "/vrmi/mesh", "/vrmi/video", "/other")
_BLOB_FORMATS = ("png", "webp", "jpeg", "draco", "")
_COMPRESSION = (CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE)


def _session(data: bytes) -> tuple[Path, bool]:
    """A session file whose MCAP container is sound (so CRCs and indexes pass) and whose
    messages the input makes: per message its topic, encoding, time and payload, the payload
    JSON as it stands or a blob's bytes that the writer's codec wraps. -> (path, whether the
    input asks for it to be read as possibly incomplete)."""
    r = Reader(data)
    flags = r.u8()
    path = _scratch_dir() / "records.mcap"
    with open(path, "wb") as f:
        writer = Writer(f, chunk_size=256 << (flags >> 4), compression=_COMPRESSION[flags % 3])
        writer.start()
        channels: dict[tuple[str, str], int] = {}
        while r.left():
            topic, kind, time_ms = r.choice(_TOPICS), r.u8(), r.u16()
            payload = r.take(r.u16())
            encoding = "json" if kind & 1 == 0 else "cbor"
            if kind & 2:  # a blob: its bytes and meta as the session writer would store them
                meta = {"format": _BLOB_FORMATS[(kind >> 2 & 7) % len(_BLOB_FORMATS)],
                        "source": "video" if kind & 32 else "photo"}
                payload = codec.dumps(codec.blob_to_json(time_ms / 1000, payload, meta))
            if (topic, encoding) not in channels:
                schema = writer.register_schema(topic, "jsonschema", b"{}")
                channels[topic, encoding] = writer.register_channel(topic, encoding, schema)
            writer.add_message(channels[topic, encoding], log_time=time_ms * 1_000_000,
                               data=payload, publish_time=time_ms * 1_000_000)
        if flags & 8 == 0:  # else cut off as by a crash: no footer, and maybe a chunk unwritten
            writer.finish()
    return path, bool(flags & 4)


def _read(path: Path, allow_incomplete: bool) -> None:
    """Everything a reader of the session asks of it."""
    s = open_session(path, allow_incomplete=allow_incomplete)
    _ = s.times, s.tracked, s.quats, s.translations, s.keypoints2d, s.summary, s.frames
    if len(s):
        s.frame_at(0.0)
    for channel in s.blob_channels:
        s.blobs(channel)


def session_file(data: bytes) -> None:
    """The input as a session file, read whole and then as a crashed writer's file may be."""
    path = _scratch("session.mcap", data)
    try:
        _read(path, allow_incomplete=False)
    except SessionError:
        pass
    _read(path, allow_incomplete=True)


def session_records(data: bytes) -> None:
    _read(*_session(data))


def upload(data: bytes) -> None:
    """A session's upload, and every blob it makes must go on the wire."""
    made = prepare_upload(_session(data)[0])
    for name, blob in made.blobs.items():
        wire.split_blob(name, blob)


# --- Files a user hands a command: camera files, photos, textures --------------------------

def intrinsics(data: bytes) -> None:
    """`--intrinsics FILE` (JSON, or PCL's XML by its suffix), at the video's size or the file's."""
    r = Reader(data)
    flags = r.u8()
    path = _scratch("camera.xml" if flags & 1 else "camera.json", r.rest())
    load_intrinsics(path, *((640, 480) if flags & 2 else (None, None)))


def stereo_calibration(data: bytes) -> None:
    StereoCalibration.load(_scratch("stereo.json", data))


def rgbd_camera(data: bytes) -> None:
    """An RGB-D folder's camera file (intrinsics and depth unit), read as `vrmi reconstruct`
    opens the folder (sources._folder_camera: open_recording would also need the frames)."""
    r = Reader(data)
    name = r.choice(sources._CAMERA_FILES)
    path = _scratch(f"rgbd-{name}/{name}", r.rest())  # one folder per name: the first found wins
    sources._folder_camera(path.parent)


def texture_photo(data: bytes) -> None:
    """A photo given to `vrmi texture`."""
    load_photo(_scratch("photo", data))


def texture_bytes(data: bytes) -> None:
    """A texture image's bytes (a session's /vrmi/texture, `vrmi patient --texture`)."""
    texture_from_file(data)


@dataclass(frozen=True)
class Target:
    run: Callable[[bytes], object]
    entry: str  # what it drives, for the reports
    allowed: tuple[type[Exception], ...] = PROJECT_ERRORS
    max_len: int = 4096  # libFuzzer's -max_len for it
    short_inputs: int = 300  # seeded mutations in `make test`'s short run (slow decoders fewer)


TARGETS: dict[str, Target] = {
    "wire_pose": Target(wire.decode_pose, "streaming.wire.decode_pose", max_len=1100),
    "wire_chunk": Target(wire.decode_chunk, "streaming.wire.decode_chunk", max_len=wire.MAX_MESSAGE),
    "wire_control": Target(wire.decode_control, "streaming.wire.decode_control",
                           max_len=wire.MAX_CONTROL + 16),
    "wire_stream": Target(wire_stream, "streaming.wire.StreamDecoder + message_type + decoders"),
    # A room's handlers never raise: any exception is a relay connection handler's crash.
    "room": Target(room, "streaming.rooms.Room.on_patient_message / on_doctor_message, uploads",
                   allowed=(), max_len=1 << 14, short_inputs=200),
    "room_control": Target(room_control, "streaming.rooms.Room: control messages (hello, offer, ping)",
                           allowed=(), max_len=wire.MAX_CONTROL),
    "session_file": Target(session_file, "recording.open_session (the file's bytes)", max_len=1 << 14),
    "session_records": Target(session_records, "recording.open_session (sound MCAP, fuzzed messages)",
                              max_len=1 << 14, short_inputs=200),
    "upload": Target(upload, "pipeline.upload.prepare_upload", max_len=1 << 15, short_inputs=60),
    "intrinsics": Target(intrinsics, "capture.load_intrinsics (JSON and XML)"),
    "stereo_calibration": Target(stereo_calibration, "reconstruct.stereo.StereoCalibration.load"),
    "rgbd_camera": Target(rgbd_camera, "reconstruct.sources: an RGB-D folder's camera file"),
    "texture_photo": Target(texture_photo, "texture.photos.load_photo", max_len=1 << 14,
                            short_inputs=150),
    "texture_bytes": Target(texture_bytes, "pipeline.transmission.texture_from_file",
                            max_len=1 << 14, short_inputs=150),
}
