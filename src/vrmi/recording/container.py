"""The messages of a session's MCAP file, read record by record with every size the file
declares bounded (vrmi.limits): a record's length by what is left of the file and
MAX_CHUNK_BYTES, a chunk's decompressed size by MAX_CHUNK_BYTES (checked on its declared
size before decompressing, and decompressing stops there) and all chunks by MAX_EXPANSION
times the file, channels by MAX_CHANNELS. The mcap library's StreamReader bounds none of
these (it decompresses whatever a chunk holds, parses the whole summary), so only its parsers
of single records are used, each on exactly its record's bytes.

A file cut off (a crashed writer) or garbled stops the pass quietly at its first bad byte,
noting why; a file that declares more than a limit raises SessionError at once.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Protocol, TypeVar

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Message

from vrmi import limits
from vrmi.recording.errors import SessionError

MCAP_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_SKIP_PIECE = 1 << 20  # skipped records (attachments, indexes) are read in pieces this size
_ParseErrors = (EndOfFile, struct.error, UnicodeDecodeError, ValueError)
R = TypeVar("R")


@dataclass
class Scan:
    """How a pass over the file ended: complete (footer read) or at the first damage."""

    complete: bool = False
    damage: str | None = None


class _Cut(Exception):
    """Where the good bytes end, and why."""


class _Exact:
    """Bytes whose read(n) returns exactly n bytes or raises EndOfFile.

    mcap's parsers accept a short read, so a record cut off would parse as garbage.
    """

    def __init__(self, data: bytes | memoryview) -> None:
        self._data = memoryview(data)
        self._at = 0

    def read(self, n: int) -> bytes:
        if n < 0 or n > len(self._data) - self._at:
            raise EndOfFile()
        self._at += n
        return bytes(self._data[self._at - n:self._at])


def _parse(read: Callable[[ReadDataStream], R], body: bytes | memoryview, what: str,
           offset: int) -> R:
    try:
        return read(ReadDataStream(_Exact(body)))  # type: ignore[arg-type]  # read(n) is all it needs
    except _ParseErrors:
        raise _Cut(f"unreadable after byte {offset}: a damaged {what} record") from None


@dataclass
class _Pass:
    """One pass over a file: what it has read, and what is left of its decompression budget."""

    path: Path
    size: int
    file: BinaryIO
    budget: int = 0
    crc: int = 0
    channels: dict[int, Channel] = field(default_factory=dict)

    def refuse(self, why: str) -> SessionError:
        return SessionError(f"{self.path}: damaged session ({why})")

    def read(self, n: int, in_crc: bool = True) -> bytes:
        if n > self.size - self.file.tell():
            raise _Cut("it ends in the middle of a record")
        data = self.file.read(n)
        if len(data) != n:
            raise _Cut("it ends in the middle of a record")
        if in_crc:
            self.crc = zlib.crc32(data, self.crc)
        return data

    def skip(self, n: int, in_crc: bool) -> None:
        while n:
            n -= len(self.read(min(n, _SKIP_PIECE), in_crc))

    def channel(self, channel: Channel, offset: int) -> None:
        if len(channel.topic) > limits.MAX_TOPIC_CHARS:
            raise self.refuse(f"a channel after byte {offset} has a topic of "
                              f"{len(channel.topic)} characters, more than "
                              f"{limits.MAX_TOPIC_CHARS}")
        if channel.id not in self.channels and len(self.channels) >= limits.MAX_CHANNELS:
            raise self.refuse(f"more than {limits.MAX_CHANNELS} channels")
        self.channels[channel.id] = channel

    def message(self, message: Message, offset: int) -> tuple[Channel, Message]:
        if message.channel_id not in self.channels:
            raise _Cut(f"a message after byte {offset} has no channel")
        return self.channels[message.channel_id], message


def messages(path: Path, scan: Scan) -> Iterator[tuple[Channel, Message]]:
    """Every message in file order; stops quietly at the first unreadable byte, noting why in
    scan; SessionError for a file that declares more than a limit."""
    size = path.stat().st_size
    with open(path, "rb") as file:
        state = _Pass(path, size, file, budget=limits.MAX_EXPANSION * size + limits.MAX_CHUNK_BYTES)
        try:
            if state.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise _Cut("not an MCAP file")
            yield from _data_section(state)
            _summary_section(state)
            scan.complete = True
        except _Cut as cut:
            scan.damage = str(cut)


def _record_head(state: _Pass) -> tuple[int, int, int]:
    """(offset, opcode, length) of the next record, its length within the file."""
    offset = state.file.tell()
    if offset == state.size:
        raise _Cut("it ends without the MCAP footer")
    opcode, length = _RECORD_HEAD.unpack(state.read(_RECORD_HEAD.size))
    if length > state.size - state.file.tell():
        raise _Cut("it ends in the middle of a record")
    return offset, opcode, length


def _data_section(state: _Pass) -> Iterator[tuple[Channel, Message]]:
    """The records up to DataEnd, whose CRC of every byte before it is checked."""
    while True:
        crc = state.crc
        offset, opcode, length = _record_head(state)
        if opcode not in (Opcode.CHANNEL, Opcode.MESSAGE, Opcode.CHUNK, Opcode.DATA_END):
            state.skip(length, in_crc=True)
            continue
        if length > limits.MAX_CHUNK_BYTES:
            raise state.refuse(f"a record of {length} bytes after byte {offset}, more than "
                               f"the {limits.MAX_CHUNK_BYTES} allowed")
        body = state.read(length)
        if opcode == Opcode.DATA_END:
            end = _parse(DataEnd.read, body, "data end", offset)
            if end.data_section_crc not in (0, crc):
                raise _Cut(f"unreadable after byte {offset}: the data section's CRC does "
                           f"not match")
            return
        if opcode == Opcode.CHUNK:
            chunk = _parse(Chunk.read, body, "chunk", offset)
            yield from _records(state, _decompress(state, chunk, offset), offset)
        else:
            yield from _records(state, _RECORD_HEAD.pack(opcode, length) + body, offset)


def _summary_section(state: _Pass) -> None:
    """Skips the summary (indexes and statistics, which the reader does not need) to the
    footer and the closing magic."""
    while True:
        _, opcode, length = _record_head(state)
        state.skip(length, in_crc=False)
        if opcode == Opcode.FOOTER:
            if state.read(len(MCAP_MAGIC), in_crc=False) != MCAP_MAGIC:
                raise _Cut("it ends without the closing MCAP magic")
            return


def _records(state: _Pass, data: bytes, offset: int) -> Iterator[tuple[Channel, Message]]:
    """The channels and messages among the records in data (a chunk's, or one record)."""
    view, at = memoryview(data), 0
    while at < len(view):
        if len(view) - at < _RECORD_HEAD.size:
            raise _Cut(f"unreadable after byte {offset}: a record cut off inside a chunk")
        opcode, length = _RECORD_HEAD.unpack_from(view, at)
        at += _RECORD_HEAD.size
        if length > len(view) - at:
            raise _Cut(f"unreadable after byte {offset}: a record cut off inside a chunk")
        body = view[at:at + length]
        at += length
        if opcode == Opcode.CHANNEL:
            state.channel(_parse(Channel.read, body, "channel", offset), offset)
        elif opcode == Opcode.MESSAGE:
            yield state.message(_message(body, offset), offset)


def _message(body: memoryview, offset: int) -> Message:
    """A message record; parsed here rather than by mcap, as the reader's hottest step."""
    if len(body) < _MESSAGE_HEAD.size:
        raise _Cut(f"unreadable after byte {offset}: a damaged message record")
    channel_id, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(body)
    return Message(channel_id=channel_id, sequence=sequence, log_time=log_time,
                   publish_time=publish_time, data=bytes(body[_MESSAGE_HEAD.size:]))


def _decompress(state: _Pass, chunk: Chunk, offset: int) -> bytes:
    """A chunk's records, decompressed no further than the size it declares."""
    size = chunk.uncompressed_size
    if size > limits.MAX_CHUNK_BYTES:
        raise state.refuse(f"a chunk after byte {offset} declares {size} bytes uncompressed, "
                           f"more than the {limits.MAX_CHUNK_BYTES} a chunk may hold")
    if size > state.budget:
        raise state.refuse(f"its chunks decompress to more than {limits.MAX_EXPANSION} times "
                           f"the file's {state.size} bytes")
    state.budget -= size
    try:
        if chunk.compression == "zstd":
            reader = zstandard.ZstdDecompressor().stream_reader(chunk.data, read_across_frames=True)
            data = _read_up_to(reader, size + 1)
        elif chunk.compression == "lz4":
            data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=size + 1)
        elif chunk.compression == "":
            data = chunk.data
        else:
            raise _Cut(f"unreadable after byte {offset}: chunk compression "
                       f"{chunk.compression[:32]!r} (zstd, lz4 or none)")
    except (zstandard.ZstdError, RuntimeError) as exc:
        raise _Cut(f"unreadable after byte {offset}: a chunk does not decompress ({exc})") from None
    if len(data) != size:
        raise _Cut(f"unreadable after byte {offset}: a chunk decompresses to other than the "
                   f"{size} bytes it declares")
    if chunk.uncompressed_crc not in (0, zlib.crc32(data)):
        raise _Cut(f"unreadable after byte {offset}: a chunk's CRC does not match")
    return data


class _Reader(Protocol):
    def read(self, n: int) -> bytes: ...


def _read_up_to(reader: _Reader, n: int) -> bytes:
    """At most n bytes from reader, fewer only at its end."""
    out = bytearray()
    while len(out) < n:
        piece = reader.read(n - len(out))
        if not piece:
            break
        out += piece
    return bytes(out)
