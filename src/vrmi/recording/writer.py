"""Writing a session file: the header first, then poses, blobs and a summary, into
"<path>.partial", renamed to path on a clean close. The layout is in docs/session.md."""

from __future__ import annotations

import contextlib
import json
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import BinaryIO, Literal

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from vrmi import __version__, limits
from vrmi.recording import codec
from vrmi.recording.errors import SessionError
from vrmi.records import AngleFrame, MeshSessionHeader, PoseFrame, SessionHeader

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}
_BINARY = getattr(os, "O_BINARY", 0)  # Windows: no newline translation


def partial_path(path: str | Path) -> Path:
    """Where a session for path is written until it is complete."""
    path = Path(path)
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


@dataclass
class _HandChannels:
    """What the writer knows of one hand's channels: where each goes next."""

    topics: tuple[str, str]  # its pose and angles topics (codec.HAND_TOPICS)
    pose_channel: int
    frames: int = 0
    last_index: int = -1
    last_time: float = -math.inf
    angles_channel: int | None = None  # registered with the first angles
    last_angles: int = -1


class SessionWriter:
    """Writes a session to "<path>.partial", renamed to path by a clean close().

    Chunks are flushed every `flush_every` frames, so a writer that dies loses at
    most that many frames; the .partial it leaves is read by
    open_session(partial, allow_incomplete=True). abort() (and an exception inside
    the with block) keeps the .partial, flushed, for that purpose; nothing is
    ever left at path itself. A MeshSessionHeader makes a mesh-only session: blobs and a
    summary, no poses. second: a second hand's header (since 1.3), whose poses and angles
    are written with hand=1.
    """

    def __init__(self, path: str | Path, header: SessionHeader | MeshSessionHeader, *,
                 compression: Literal["zstd", "lz4"] = "zstd", flush_every: int = 30,
                 second: SessionHeader | None = None) -> None:
        self.path = Path(path)
        self.partial_path = partial_path(self.path)
        if compression not in _COMPRESSION:
            raise SessionError(f"{self.path}: unknown compression {compression!r} (zstd or lz4)")
        if flush_every < 1:
            raise SessionError(f"{self.path}: flush_every must be >= 1, got {flush_every}")
        header_message = self._encode("the header", codec.HEADER_TOPIC,
                                      lambda: codec.header_to_json(header))
        if second is not None and not isinstance(header, SessionHeader):
            raise SessionError(f"{self.path}: a mesh-only session holds no second hand")
        if second is not None and not isinstance(second, SessionHeader):
            raise SessionError(f"{self.path}: the second hand's header is not a hand's")
        second_message = None if second is None else self._encode(
            "the second hand's header", codec.SECOND_HEADER_TOPIC, lambda: codec.header_to_json(second))
        check_writable(self.path)
        try:
            # Health data: readable by its owner only. A .partial an earlier run left would
            # keep its own mode, so it goes first.
            self.partial_path.unlink(missing_ok=True)
            fd = os.open(self.partial_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | _BINARY, 0o600)
            self._file: BinaryIO = os.fdopen(fd, "wb")
        except OSError as exc:
            raise SessionError(f"{self.path}: cannot write a session there "
                               f"({exc.strerror or exc}: {self.partial_path})") from exc
        self._n_joints = [codec.n_joints(header)] + ([] if second is None else [codec.n_joints(second)])
        self._flush_every = flush_every
        self._closed = False
        self._hands: list[_HandChannels] = []
        self._poses = 0  # of all hands, for the flushes
        self._end_ns = 0
        self._sequence: dict[int, int] = {}
        self._blob_channels: dict[str, int] = {}
        self._summary_written = False
        self._mcap = Writer(self._file, compression=_COMPRESSION[compression])
        try:
            self._guard(lambda: self._start(header_message, codec.header_schema(header), second_message))
        except SessionError:
            self.abort()
            raise

    def _start(self, header_message: bytes, header_schema: dict, second_message: bytes | None) -> None:
        self._mcap.start(library=f"vrmi {__version__}; {LIBRARY_IDENTIFIER}")
        header = self._channel(codec.HEADER_TOPIC, header_schema)
        self._hands.append(_HandChannels(codec.HAND_TOPICS[0],
                                         self._channel(codec.POSE_TOPIC, codec.POSE_SCHEMA)))
        self._summary_channel = self._channel(codec.SUMMARY_TOPIC, codec.SUMMARY_SCHEMA)
        self._mcap.add_message(header, log_time=0, publish_time=0, data=header_message)
        if second_message is not None:
            second = self._channel(codec.SECOND_HEADER_TOPIC, codec.HEADER_SCHEMA)
            self._hands.append(_HandChannels(codec.HAND_TOPICS[1],
                                             self._channel(codec.SECOND_POSE_TOPIC, codec.POSE_SCHEMA)))
            self._mcap.add_message(second, log_time=0, publish_time=0, data=second_message)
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

    def _encode(self, what: str, topic: str, build: Callable[[], dict]) -> bytes:
        """The message build() makes, within what a reader takes on topic."""
        try:
            data = codec.dumps(build())
        except (TypeError, ValueError) as exc:
            raise SessionError(f"{self.path}: cannot store {what} ({exc})") from exc
        if len(data) > codec.max_message_bytes(topic):
            raise SessionError(f"{self.path}: cannot store {what} ({len(data)} bytes of JSON, "
                               f"more than the {codec.max_message_bytes(topic)} a reader takes)")
        return data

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

    def _hand(self, hand: int, what: str) -> _HandChannels:
        self._check_open()
        if not self._n_joints[0]:
            raise SessionError(f"{self.path}: a mesh-only session holds no {what}")
        if hand not in range(len(self._hands)):
            raise SessionError(f"{self.path}: no hand {hand!r} in this session (it holds "
                               f"{len(self._hands)}; a second one is given to the writer)")
        return self._hands[hand]

    def write_pose(self, frame: PoseFrame, hand: int = 0) -> None:
        """Append one frame of a hand (0, or 1: the second hand); index must increase and
        time_s must not decrease, in each hand."""
        h = self._hand(hand, "poses")
        if frame.index <= h.last_index:
            raise SessionError(f"{self.path}: frame index {frame.index} comes after "
                               f"{h.last_index}; indices must increase")
        if frame.time_s < h.last_time:
            raise SessionError(f"{self.path}: frame {frame.index} at {frame.time_s} s comes "
                               f"after {h.last_time} s; times must not decrease")
        if h.frames == limits.MAX_FRAMES:
            raise SessionError(f"{self.path}: a session holds at most {limits.MAX_FRAMES} frames")
        ns = self._ns(frame.time_s, f"frame {frame.index}")
        data = self._encode(f"frame {frame.index}", h.topics[0],
                            lambda: codec.frame_to_json(frame, self._n_joints[hand]))
        self._add(h.pose_channel, ns, data)
        h.last_index, h.last_time = frame.index, frame.time_s
        h.frames += 1
        self._poses += 1
        if self._poses % self._flush_every == 0:
            self._guard(self._mcap.flush)

    def write_angles(self, frame: AngleFrame, hand: int = 0) -> None:
        """Append one frame's joint angles (/vrmi/angles, since 1.2) of a hand (0 or 1, as
        write_pose): frame.index a pose's index, increasing; a session without angles has
        no such channel."""
        h = self._hand(hand, "joint angles")
        if frame.index <= h.last_angles:
            raise SessionError(f"{self.path}: angles of frame {frame.index} come after those of "
                               f"{h.last_angles}; indices must increase")
        ns = self._ns(frame.time_s, f"angles of frame {frame.index}")
        data = self._encode(f"the angles of frame {frame.index}", h.topics[1],
                            lambda: codec.angles_to_json(frame))
        if h.angles_channel is None:
            self._guard(lambda: setattr(h, "angles_channel",
                                        self._channel(h.topics[1], codec.ANGLES_SCHEMA)))
        assert h.angles_channel is not None
        self._add(h.angles_channel, ns, data)
        h.last_angles = frame.index

    def write_blob(self, channel: str, time_s: float, data: bytes, meta: dict) -> None:
        """Append one binary payload (JPEG frame, PNG texture, Draco mesh...) to a channel.

        channel: a topic such as "/vrmi/video"; meta: any JSON-serialisable dict, kept verbatim.
        """
        self._check_open()
        if not isinstance(channel, str) or not channel.startswith("/"):
            raise SessionError(f"{self.path}: blob channel {channel!r} must start with '/'")
        if channel in codec.RESERVED_TOPICS:
            raise SessionError(f"{self.path}: {channel} is reserved; pick another blob channel")
        if len(channel) > limits.MAX_TOPIC_CHARS:
            raise SessionError(f"{self.path}: blob channel {channel[:40]}... is longer than "
                               f"{limits.MAX_TOPIC_CHARS} characters")
        ns = self._ns(time_s, f"blob on {channel}")
        message = self._encode(f"a blob on {channel}", channel,
                               lambda: codec.blob_to_json(time_s, data, meta))
        if channel not in self._blob_channels:
            if len(self._blob_channels) + len(codec.RESERVED_TOPICS) == limits.MAX_CHANNELS:
                raise SessionError(f"{self.path}: a session holds at most {limits.MAX_CHANNELS} "
                                   f"channels")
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
        # The reader's JSON limits (depth, numbers) on a summary the caller built.
        data = self._encode("the summary", codec.SUMMARY_TOPIC,
                            lambda: limits.load_json(codec.dumps(summary), limits.MAX_SUMMARY_BYTES))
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
