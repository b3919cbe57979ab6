"""Session files: an MCAP container with a header, one pose per frame, blobs and a summary.

The layout of every channel is in docs/session.md. Every message is JSON; the
reader streams the file record by record, so a file whose writer died part-way
still yields every chunk that reached the disk.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from types import TracebackType
from typing import BinaryIO, Literal

import numpy as np
from mcap.exceptions import EndOfFile, RecordLengthLimitExceeded
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from vrmi import __version__
from vrmi.errors import VrmiError
from vrmi.recording import codec
from vrmi.records import PoseFrame, SessionHeader

MCAP_MAGIC = b"\x89MCAP0\r\n"
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}


class SessionError(VrmiError):
    """A session file that cannot be written or read; the message starts with its path."""


def _partial_path(path: Path) -> Path:
    return path.with_name(path.name + ".partial")


def check_writable(path: str | Path) -> None:
    """Raise SessionError now if a session could not be written at path later,
    so that long processing never ends in a failed write."""
    path = Path(path)
    if path.is_dir():
        raise SessionError(f"{path}: cannot write a session there (it is a directory)")
    parent = path.parent
    if parent.exists() and not parent.is_dir():
        raise SessionError(f"{path}: cannot write a session there (Not a directory: {parent})")
    if not parent.exists():
        raise SessionError(f"{path}: cannot write a session there (no such folder: {parent})")
    if not os.access(parent, os.W_OK):
        raise SessionError(f"{path}: cannot write a session there (folder {parent} is not writable)")


class SessionWriter:
    """Writes a session to "<path>.partial", renamed to path by a clean close().

    Chunks are flushed every `flush_every` frames, so a writer that dies loses at
    most that many frames; the .partial it leaves is read by
    open_session(partial, allow_incomplete=True). abort() (and an exception inside
    the with block) keeps the .partial, flushed, for that purpose; nothing is
    ever left at path itself.
    """

    def __init__(self, path: str | Path, header: SessionHeader, *,
                 compression: Literal["zstd", "lz4"] = "zstd", flush_every: int = 30) -> None:
        self.path = Path(path)
        self.partial_path = _partial_path(self.path)
        if compression not in _COMPRESSION:
            raise SessionError(f"{self.path}: unknown compression {compression!r} (zstd or lz4)")
        if flush_every < 1:
            raise SessionError(f"{self.path}: flush_every must be >= 1, got {flush_every}")
        header_message = self._encode("the header", lambda: codec.header_to_json(header))
        check_writable(self.path)
        try:
            self._file: BinaryIO = open(self.partial_path, "wb")
        except OSError as exc:
            raise SessionError(f"{self.path}: cannot write a session there "
                               f"({exc.strerror or exc}: {self.partial_path})") from exc
        self._n_joints = len(header.joint_names)
        self._flush_every = flush_every
        self._closed = False
        self._frames = 0
        self._last_index = -1
        self._last_time = -math.inf
        self._end_ns = 0
        self._sequence: dict[int, int] = {}
        self._blob_channels: dict[str, int] = {}
        self._summary_written = False
        self._mcap = Writer(self._file, compression=_COMPRESSION[compression])
        try:
            self._guard(lambda: self._start(header_message))
        except SessionError:
            self.abort()
            raise

    def _start(self, header_message: bytes) -> None:
        self._mcap.start(library=f"vrmi {__version__}; {LIBRARY_IDENTIFIER}")
        header = self._channel(codec.HEADER_TOPIC, codec.HEADER_SCHEMA)
        self._pose_channel = self._channel(codec.POSE_TOPIC, codec.POSE_SCHEMA)
        self._summary_channel = self._channel(codec.SUMMARY_TOPIC, codec.SUMMARY_SCHEMA)
        self._mcap.add_message(header, log_time=0, publish_time=0, data=header_message)
        # A reader needs the header to recognise a crashed file at all.
        self._mcap.flush()

    def _channel(self, topic: str, schema: dict) -> int:
        schema_id = self._mcap.register_schema(
            name=schema["title"], encoding=SchemaEncoding.JSONSchema,
            data=json.dumps(schema).encode())
        return self._mcap.register_channel(topic, MessageEncoding.JSON, schema_id)

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def _encode(self, what: str, build: Callable[[], dict]) -> bytes:
        try:
            return codec.dumps(build())
        except (TypeError, ValueError) as exc:
            raise SessionError(f"{self.path}: cannot store {what} ({exc})") from exc

    def _guard(self, write: Callable[[], object]) -> None:
        try:
            write()
        except OSError as exc:
            raise SessionError(f"{self.path}: cannot write {self.partial_path} ({exc})") from exc

    def _check_open(self) -> None:
        if self._closed:
            raise SessionError(f"{self.path}: the session writer is closed")

    def _add(self, channel: int, ns: int, data: bytes) -> None:
        sequence = self._sequence.get(channel, 0)
        self._sequence[channel] = sequence + 1
        self._end_ns = max(self._end_ns, ns)
        self._guard(lambda: self._mcap.add_message(
            channel, log_time=ns, publish_time=ns, data=data, sequence=sequence))

    def write_pose(self, frame: PoseFrame) -> None:
        """Append one frame; index must increase and time_s must not decrease."""
        self._check_open()
        if frame.index <= self._last_index:
            raise SessionError(f"{self.path}: frame index {frame.index} comes after "
                               f"{self._last_index}; indices must increase")
        if frame.time_s < self._last_time:
            raise SessionError(f"{self.path}: frame {frame.index} at {frame.time_s} s comes "
                               f"after {self._last_time} s; times must not decrease")
        ns = self._ns(frame.time_s, f"frame {frame.index}")
        data = self._encode(f"frame {frame.index}",
                            lambda: codec.frame_to_json(frame, self._n_joints))
        self._add(self._pose_channel, ns, data)
        self._last_index, self._last_time = frame.index, frame.time_s
        self._frames += 1
        if self._frames % self._flush_every == 0:
            self._guard(self._mcap.flush)

    def write_blob(self, channel: str, time_s: float, data: bytes, meta: dict) -> None:
        """Append one binary payload (JPEG frame, PNG texture, Draco mesh...) to a channel.

        channel: a topic such as "/vrmi/video"; meta: any JSON-serialisable dict, kept verbatim.
        """
        self._check_open()
        if not isinstance(channel, str) or not channel.startswith("/"):
            raise SessionError(f"{self.path}: blob channel {channel!r} must start with '/'")
        if channel in codec.RESERVED_TOPICS:
            raise SessionError(f"{self.path}: {channel} is reserved; pick another blob channel")
        ns = self._ns(time_s, f"blob on {channel}")
        message = self._encode(f"a blob on {channel}",
                               lambda: codec.blob_to_json(time_s, data, meta))
        if channel not in self._blob_channels:
            image = str(meta.get("format", "")) in codec.IMAGE_FORMATS
            schema = codec.blob_schema("foxglove.CompressedImage" if image else "vrmi.Blob")
            self._guard(lambda: self._blob_channels.setdefault(
                channel, self._channel(channel, schema)))
        self._add(self._blob_channels[channel], ns, message)

    def write_summary(self, summary: dict) -> None:
        """Write the one /vrmi/summary message (e.g. the processing report)."""
        self._check_open()
        if self._summary_written:
            raise SessionError(f"{self.path}: the summary was already written")
        if not isinstance(summary, dict):
            raise SessionError(f"{self.path}: summary must be a dict, got {type(summary).__name__}")
        data = self._encode("the summary", lambda: summary)
        self._add(self._summary_channel, self._end_ns, data)
        self._summary_written = True

    def _ns(self, time_s: float, what: str) -> int:
        try:
            return codec.to_ns(time_s, what)
        except ValueError as exc:
            raise SessionError(f"{self.path}: {exc}") from exc

    def close(self) -> None:
        """Finish the MCAP file and move it to path. Does nothing if already closed."""
        if self._closed:
            return
        self._closed = True
        try:
            self._mcap.finish()
            self._file.flush()
            # Without fsync a power cut after the rename can leave an empty file at path.
            os.fsync(self._file.fileno())
            self._file.close()
            os.replace(self.partial_path, self.path)
        except OSError as exc:
            with contextlib.suppress(OSError):
                self._file.close()
            raise SessionError(f"{self.path}: cannot finish the session ({exc})") from exc

    def abort(self) -> None:
        """Stop without publishing: flush what was written to the .partial and leave it."""
        if self._closed:
            return
        self._closed = True
        # Whatever stopped the writer is the error to report, not a failure to flush after it.
        with contextlib.suppress(Exception):
            self._mcap.flush()
        with contextlib.suppress(OSError):
            self._file.close()


class _ExactReader:
    """A file whose read(n) returns exactly n bytes or raises EndOfFile.

    mcap's stream reader accepts a short read, so a record cut off by a crash
    would parse as garbage; refusing reads past the end also stops a corrupt
    length field from allocating gigabytes.
    """

    def __init__(self, file: BinaryIO, size: int) -> None:
        self._file = file
        self._size = size

    def read(self, n: int) -> bytes:
        if n > self._size - self._file.tell():
            raise EndOfFile()
        data = self._file.read(n)
        if len(data) != n:
            raise EndOfFile()
        return data


@dataclass
class _Scan:
    """How a pass over the file ended: complete (footer read) or at the first damage."""

    complete: bool = False
    damage: str | None = None


def _messages(path: Path, scan: _Scan) -> Iterator[tuple[Channel, Message]]:
    """Every message in file order; stops quietly at the first unreadable byte, noting why."""
    size = path.stat().st_size
    with open(path, "rb") as file:
        records = StreamReader(_ExactReader(file, size), validate_crcs=True,
                               record_size_limit=size).records
        channels: dict[int, Channel] = {}
        while True:
            offset = file.tell()
            try:
                record = next(records)
            except StopIteration:
                scan.complete = True
                return
            # Any failure to parse is where the good bytes end: truncation, bad CRC, garbage.
            except Exception as exc:
                scan.damage = _damage(exc, offset, size)
                return
            if isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                if record.channel_id not in channels:
                    scan.damage = f"a message after byte {offset} has no channel"
                    return
                yield channels[record.channel_id], record


def _damage(exc: Exception, offset: int, size: int) -> str:
    """Why a pass stopped at offset; a record longer than the file counts as cut off."""
    if isinstance(exc, EndOfFile) and offset == size:
        return "it ends without the MCAP footer"
    if isinstance(exc, (EndOfFile, RecordLengthLimitExceeded)):
        return "it ends in the middle of a record"
    return f"unreadable after byte {offset}: {type(exc).__name__}: {exc}"


def _not_session(path: Path, why: str) -> SessionError:
    return SessionError(f"{path}: not a vrmi session ({why})")


def _check_magic(path: Path) -> None:
    try:
        with open(path, "rb") as file:
            head = file.read(len(MCAP_MAGIC))
    except FileNotFoundError:
        raise _not_session(path, "no such file") from None
    except IsADirectoryError:
        raise _not_session(path, "it is a directory") from None
    except OSError as exc:
        raise _not_session(path, exc.strerror or str(exc)) from exc
    if not head:
        raise _not_session(path, "the file is empty")
    if head != MCAP_MAGIC:
        raise _not_session(path, "truncated inside the MCAP magic" if MCAP_MAGIC.startswith(head)
                           else "not an MCAP file")


def _why(exc: Exception) -> str:
    return f"missing field {exc}" if isinstance(exc, KeyError) else f"{type(exc).__name__}: {exc}"


def _json(path: Path, channel: Channel, message: Message) -> dict:
    """The JSON object a message carries."""
    if channel.message_encoding != MessageEncoding.JSON:
        raise SessionError(f"{path}: {channel.topic} has message encoding "
                           f"{channel.message_encoding!r}, expected json")
    try:
        value = json.loads(message.data)
    except ValueError as exc:
        raise SessionError(f"{path}: damaged {channel.topic} message ({exc})") from exc
    if not isinstance(value, dict):
        raise SessionError(f"{path}: damaged {channel.topic} message (not a JSON object)")
    return value


def _damaged(path: Path, channel: Channel, message: Message, exc: Exception) -> SessionError:
    return SessionError(f"{path}: damaged {channel.topic} message at "
                        f"{message.log_time / 1e9:.3f} s ({_why(exc)})")


class Session:
    """A session read from disk: header, frames and summary in memory, blobs read on demand.

    N frames, J joints. Pose arrays are NaN where a frame has no value (untracked frames).
    """

    def __init__(self, path: Path, header: SessionHeader, frames: list[PoseFrame],
                 summary: dict | None, blob_channels: tuple[str, ...], complete: bool) -> None:
        self.path = path
        self.header = header
        self._frames = frames
        self.summary = summary
        self.blob_channels = blob_channels
        self.complete = complete

    def __len__(self) -> int:
        return len(self._frames)

    def __repr__(self) -> str:
        state = "" if self.complete else ", incomplete"
        return f"Session({str(self.path)!r}, {len(self)} frames{state})"

    @property
    def frames(self) -> list[PoseFrame]:
        """All frames in file order (a new list each call)."""
        return list(self._frames)

    def frame(self, i: int) -> PoseFrame:
        """The i-th stored frame (a position, like a list index; not PoseFrame.index)."""
        return self._frames[i]

    def frame_at(self, time_s: float) -> PoseFrame:
        """The last frame whose time_s <= time_s; the first frame for earlier times."""
        if not self._frames:
            raise IndexError(f"{self.path}: the session has no frames")
        if not math.isfinite(time_s):
            raise ValueError(f"time_s must be finite, got {time_s}")
        i = int(np.searchsorted(self.times, time_s, side="right")) - 1
        return self._frames[max(i, 0)]

    @cached_property
    def times(self) -> np.ndarray:
        """(N,) capture times, seconds."""
        return _frozen(np.array([f.time_s for f in self._frames], dtype=np.float64))

    @cached_property
    def tracked(self) -> np.ndarray:
        """(N,) bool."""
        return _frozen(np.array([f.tracked for f in self._frames], dtype=bool))

    @cached_property
    def quats(self) -> np.ndarray:
        """(N, J, 4) local joint rotations (x, y, z, w)."""
        n_joints = len(self.header.joint_names)
        return _stack([f.quats for f in self._frames], (n_joints, 4))

    @cached_property
    def translations(self) -> np.ndarray:
        """(N, 3) wrist positions, camera space, metres."""
        return _stack([f.translation for f in self._frames], (3,))

    @cached_property
    def keypoints2d(self) -> np.ndarray:
        """(N, 21, 2) detected keypoints, pixels."""
        return _stack([f.keypoints2d for f in self._frames], (codec.N_KEYPOINTS, 2))

    def blobs(self, channel: str) -> list[tuple[float, dict, bytes]]:
        """(time_s, meta, data) of every blob on channel, in file order; [] for an absent channel.

        Read from the file on each call, so large video channels stay out of memory until asked.
        """
        if channel in codec.RESERVED_TOPICS:
            raise SessionError(f"{self.path}: {channel} is not a blob channel")
        scan = _Scan()
        blobs = []
        for ch, message in _messages(self.path, scan):
            if ch.topic == channel:
                try:
                    blobs.append(codec.blob_from_json(_json(self.path, ch, message)))
                except (KeyError, TypeError, ValueError) as exc:
                    raise _damaged(self.path, ch, message, exc) from exc
        if self.complete and not scan.complete:
            raise SessionError(f"{self.path}: changed since it was opened ({scan.damage})")
        return blobs


def _frozen(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


def _stack(values: list[np.ndarray | None], shape: tuple[int, ...]) -> np.ndarray:
    """(N, *shape), NaN where values[i] is None; read-only because it is cached."""
    out = np.full((len(values), *shape), np.nan)
    for i, value in enumerate(values):
        if value is not None:
            out[i] = value
    return _frozen(out)


def open_session(path: str | Path, *, allow_incomplete: bool = False) -> Session:
    """Read a session file.

    A file whose writer did not finish (a .partial, or a cut-off copy) raises
    SessionError unless allow_incomplete, which returns the frames that reached the
    disk (Session.complete is then False).
    """
    path = Path(path)
    _check_magic(path)
    scan = _Scan()
    header: SessionHeader | None = None
    frames: list[PoseFrame] = []
    summary: dict | None = None
    blob_channels: dict[str, None] = {}
    for channel, message in _messages(path, scan):
        topic = channel.topic
        if header is None:
            if topic != codec.HEADER_TOPIC:
                raise _not_session(path, f"the first message is on {topic}, "
                                         f"not {codec.HEADER_TOPIC}")
            header = _read_header(path, channel, message)
            continue
        if topic == codec.HEADER_TOPIC:
            raise SessionError(f"{path}: damaged session (a second {topic} message)")
        if topic not in (codec.POSE_TOPIC, codec.SUMMARY_TOPIC):
            blob_channels[topic] = None
            continue
        value = _json(path, channel, message)
        if topic == codec.SUMMARY_TOPIC:
            summary = value
            continue
        try:
            frames.append(codec.frame_from_json(value, len(header.joint_names)))
        except (KeyError, TypeError, ValueError) as exc:
            raise _damaged(path, channel, message, exc) from exc
    if header is None:
        raise _not_session(path, f"no {codec.HEADER_TOPIC} message" if scan.damage is None
                           else f"cut off before the {codec.HEADER_TOPIC} message: {scan.damage}")
    if not scan.complete and not allow_incomplete:
        raise SessionError(f"{path}: incomplete session ({scan.damage}, as when the writer "
                           f"stopped before close(); {len(frames)} frames are readable with "
                           f"open_session(path, allow_incomplete=True))")
    return Session(path, header, frames, summary, tuple(blob_channels), scan.complete)


def _read_header(path: Path, channel: Channel, message: Message) -> SessionHeader:
    value = _json(path, channel, message)
    try:
        codec.check_format(value)
    except ValueError as exc:
        raise _not_session(path, str(exc)) from exc
    try:
        return codec.header_from_json(value)
    except (KeyError, TypeError, ValueError) as exc:
        raise _damaged(path, channel, message, exc) from exc
