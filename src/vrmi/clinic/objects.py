"""Objects encrypted at rest (recordings, models, textures, videos) and uploads still arriving.

An object is one file, `ROOT/SS/KEY` (SS: the first two hex digits of the key's SHA-256):

    header   "VRMIOBJ1" | segment size (u32, big-endian: plaintext bytes per segment)
             | nonce (12) | the object's data key (32) wrapped with AES-256-GCM (+16 tag)
             under HKDF(master key, "vrmi objects"); the wrap's AAD: the 12 bytes before the
             nonce and the object's name
    segments nonce (12) | AES-256-GCM ciphertext | tag (16), each under the data key, AAD:
             index (u64, big-endian) | final (u8, 1 on the last segment only) | name

Every data key is random, 256 bits, one per object. Every segment but the last holds exactly
the segment size; the last holds the rest (1 byte up to a whole segment; empty only for an
empty object). So a changed byte anywhere, a file cut short (even at a segment's end),
segments reordered, or one object's file put at another key fails a tag. The name is
"object:KEY" for objects and "chunk:UPLOAD:INDEX" for an upload's chunks.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import secrets
import shutil
import struct
import time
from collections.abc import Generator, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import AESGCM

from vrmi.clinic.vault import NONCE, TamperedError, _derive, fsync_dir, make_private_dir
from vrmi.errors import VrmiError

MAGIC = b"VRMIOBJ1"
TAG = 16
_PREFIX = len(MAGIC) + 4  # what the wrap's AAD covers besides the name
HEADER = _PREFIX + NONCE + 32 + TAG
SEGMENT = 1 << 20
_MAX_SEGMENT = 64 << 20
_SEGMENT_SIZE = struct.Struct(">I")
_SEGMENT_AAD = struct.Struct(">QB")
# Server-made ids: no dot or slash, so a key is never a path of its own.
_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{7,127}\Z")
_MAX_CHUNKS = 1 << 31
Segments = Generator[bytes, None, None]  # closing one closes its file


@dataclass(frozen=True)
class ObjectInfo:
    key: str
    size: int  # plaintext bytes
    sha256: str  # hex, of the plaintext


def new_key() -> str:
    """A fresh object key (128 random bits)."""
    return secrets.token_hex(16)


def _check_id(value: str, what: str) -> str:
    if not isinstance(value, str) or not _ID.match(value):
        raise VrmiError(f"{what} {value!r}: not an id (8 to 128 letters, digits, '-' or '_')")
    return value


@contextlib.contextmanager
def _io(what: str) -> Iterator[None]:
    try:
        yield
    except OSError as e:
        raise VrmiError(f"{what}: {e.strerror or e}") from None


class _Sealing:
    """Seals plaintext, as it arrives, into one file: the header now, then whole segments."""

    def __init__(self, file: BinaryIO, name: bytes, wrap: AESGCM, segment: int) -> None:
        if not 1 <= segment <= _MAX_SEGMENT:
            raise VrmiError(f"segment size {segment}: 1 to {_MAX_SEGMENT} bytes")
        key = AESGCM.generate_key(256)
        nonce = secrets.token_bytes(NONCE)
        head = MAGIC + _SEGMENT_SIZE.pack(segment)
        file.write(head + nonce + wrap.encrypt(nonce, key, head + name))
        self._file, self._name, self._segment = file, name, segment
        self._aead = AESGCM(key)
        self._buffer = bytearray()
        self._index = 0
        self._hash = hashlib.sha256()
        self.size = 0

    def write(self, data: bytes | bytearray | memoryview) -> None:
        view = memoryview(data).cast("B")
        self._hash.update(view)
        self.size += len(view)
        if self._buffer:
            take = self._segment - len(self._buffer)
            self._buffer += view[:take]
            view = view[take:]
            if not view:  # a full buffer may yet be the last segment
                return
            self._emit(self._buffer, final=False)
            self._buffer = bytearray()
        while len(view) > self._segment:
            self._emit(view[:self._segment], final=False)
            view = view[self._segment:]
        self._buffer += view

    def finish(self) -> str:
        """Seal the last segment; the plaintext's SHA-256."""
        self._emit(self._buffer, final=True)
        self._buffer = bytearray()
        return self._hash.hexdigest()

    def _emit(self, plaintext: bytes | bytearray | memoryview, final: bool) -> None:
        nonce = secrets.token_bytes(NONCE)
        self._file.write(nonce)
        self._file.write(self._aead.encrypt(nonce, plaintext,
                                            _SEGMENT_AAD.pack(self._index, final) + self._name))
        self._index += 1


def _open_sealed(file: BinaryIO, name: bytes, wrap: AESGCM, what: str, start: int = 0,
                 stop: int | None = None) -> Segments:
    """Check the header now (TamperedError if it fails); then the plaintext segments, each
    yielded only once its tag holds, cut to the bytes [start, stop). The iterator closes file."""
    length = os.fstat(file.fileno()).st_size
    head = file.read(HEADER)
    try:
        if len(head) < HEADER or not head.startswith(MAGIC):
            raise InvalidTag
        key = wrap.decrypt(head[_PREFIX:_PREFIX + NONCE], head[_PREFIX + NONCE:], head[:_PREFIX] + name)
    except InvalidTag:
        file.close()
        raise TamperedError(f"{what}: its header fails its authentication tag "
                            "(changed, or not this object's file)") from None
    record, count = _records(head, length)
    return _segments(file, AESGCM(key), name, (record, count), what, start, stop)


def _segments(file: BinaryIO, aead: AESGCM, name: bytes, layout: tuple[int, int], what: str,
              start: int, stop: int | None) -> Segments:
    """layout: a record's bytes and how many the file holds. Only the segments holding
    [start, stop) are read: a range is served without decrypting what comes before it."""
    record, count = layout
    segment = record - NONCE - TAG
    first = start // segment
    with file:
        file.seek(HEADER + first * record)
        for index in range(first, count):
            if stop is not None and index * segment >= stop and index > first:
                return
            data = memoryview(file.read(record))
            try:
                plaintext = aead.decrypt(data[:NONCE], data[NONCE:],
                                         _SEGMENT_AAD.pack(index, index == count - 1) + name)
            except (InvalidTag, ValueError):
                raise TamperedError(f"{what}: segment {index} fails its authentication tag "
                                    "(changed, cut short, reordered or not this object's)") from None
            lo = max(0, start - index * segment)
            hi = len(plaintext) if stop is None else min(len(plaintext), stop - index * segment)
            yield plaintext if (lo, hi) == (0, len(plaintext)) else plaintext[lo:hi]


def _plain_size(path: Path) -> int:
    """Plaintext bytes, from the file's length (unauthenticated: reading checks)."""
    with open(path, "rb") as f:
        head = f.read(_PREFIX)
        length = os.fstat(f.fileno()).st_size
    if len(head) < _PREFIX:
        return 0
    _, count = _records(head, length)
    return max(0, length - HEADER - count * (NONCE + TAG))


def _records(head: bytes, length: int) -> tuple[int, int]:
    """A segment record's bytes, and how many records a file of length holds (the last
    may be shorter)."""
    record = NONCE + _SEGMENT_SIZE.unpack_from(head, len(MAGIC))[0] + TAG
    return record, max(1, -(-(length - HEADER) // record))


class ObjectWriter:
    """One object being written: nothing is at its key until commit(), and then all of it.
    As a context manager, leaving without commit() aborts."""

    def __init__(self, key: str, what: str, name: bytes, path: Path, temp_dir: Path,
                 wrap: AESGCM, segment: int, durable: bool = True) -> None:
        self.key = key
        self._durable = durable
        self._what = what
        self._path = path
        self._temp = temp_dir / f".{secrets.token_hex(8)}.tmp"
        self._done = False
        with _io(f"{what}: cannot write {self._temp}"):
            self._file = os.fdopen(os.open(self._temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600),
                                   "wb")
        try:
            self._sealing = _Sealing(self._file, name, wrap, segment)
        except BaseException:
            self.abort()
            raise

    def write(self, data: bytes | bytearray | memoryview) -> None:
        self._check_open()
        with _io(f"{self._what}: cannot write {self._temp}"):
            self._sealing.write(data)

    def commit(self, expect_sha256: str | None = None) -> ObjectInfo:
        """Seal the end, fsync, rename into place. expect_sha256: the plaintext's digest the
        sender declared; a different one aborts (VrmiError) and nothing is stored."""
        self._check_open()
        try:
            digest = self._sealing.finish()
            if expect_sha256 is not None and digest != expect_sha256.lower():
                raise VrmiError(f"{self._what}: its bytes' SHA-256 is {digest}, "
                                f"not the {expect_sha256} declared")
            with _io(f"{self._what}: cannot store it at {self._path}"):
                self._file.flush()
                if self._durable:
                    os.fsync(self._file.fileno())
                self._file.close()
                make_private_dir(self._path.parent)
                os.replace(self._temp, self._path)
                if self._durable:
                    fsync_dir(self._path.parent)
        except BaseException:
            self.abort()
            raise
        self._done = True
        return ObjectInfo(self.key, self._sealing.size, digest)

    def abort(self) -> None:
        """Drop what was written. Does nothing once committed or aborted."""
        if self._done:
            return
        self._done = True
        with contextlib.suppress(OSError):
            self._file.close()
        with contextlib.suppress(OSError):
            self._temp.unlink(missing_ok=True)

    def _check_open(self) -> None:
        if self._done:
            raise VrmiError(f"{self._what}: its writer is closed")

    def __enter__(self) -> ObjectWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.abort()


class ObjectStore:
    """Objects under root, each encrypted under its own data key, written once, whole or not
    at all, files 0600 and folders 0700. Temporary files of writers live in root/.tmp."""

    def __init__(self, root: str | os.PathLike, master_key: bytes, *,
                 segment_size: int = SEGMENT) -> None:
        self.root = Path(root)
        self._wrap = AESGCM(_derive(master_key, b"objects"))
        self._segment = segment_size
        self._temp = self.root / ".tmp"
        with _io(f"object store {self.root}"):
            make_private_dir(self._temp)

    def path(self, key: str) -> Path:
        """Where the object's file is (or would be)."""
        _check_id(key, "object key")
        return self.root / hashlib.sha256(key.encode()).hexdigest()[:2] / key

    def writer(self, key: str) -> ObjectWriter:
        path = self.path(key)
        if path.exists():
            raise VrmiError(f"object {key}: already stored (an object is written once)")
        return self._writer(key, f"object {key}", b"object:" + key.encode(), path, self._temp)

    def put(self, key: str, data: bytes | bytearray | memoryview) -> ObjectInfo:
        with self.writer(key) as w:
            w.write(data)
            return w.commit()

    def open(self, key: str, start: int = 0, stop: int | None = None) -> Segments:
        """The plaintext, segment by segment (1 MiB each by default); a segment whose tag
        fails raises TamperedError naming the object, and none of its bytes come out.
        start, stop: only the bytes [start, stop) (stop None: to the end), read and decrypted
        from the segments holding them alone; an object cut short is then found only by a
        range that reaches its last segment (what is served is authentic all the same)."""
        if start < 0 or (stop is not None and stop < start):
            raise ValueError(f"object {key}: bytes {start} to {stop} are no range")
        return self._open(self.path(key), b"object:" + key.encode(), f"object {key}", start, stop)

    def read(self, key: str) -> bytes:
        return b"".join(self.open(key))

    def exists(self, key: str) -> bool:
        return self.path(key).is_file()

    def size(self, key: str) -> int:
        """Plaintext bytes, from the file's length: open() or read() authenticates."""
        path = self.path(key)
        with _io(f"object {key}: cannot read it"):
            return _plain_size(path)

    def delete(self, key: str) -> bool:
        """Remove the object's file (its data key goes with it); False if it was not there."""
        path = self.path(key)
        with _io(f"object {key}: cannot delete it"):
            try:
                path.unlink()
            except FileNotFoundError:
                return False
            fsync_dir(path.parent)
        return True

    def sweep(self, idle_s: float = 3600.0) -> int:
        """Remove writers' temporary files untouched for idle_s (left by a killed process);
        how many. A live writer touches its file at every segment."""
        removed = 0
        cutoff = time.time() - idle_s
        with _io(f"object store {self.root}: cannot sweep {self._temp}"):
            for entry in os.scandir(self._temp):
                if entry.name.endswith(".tmp") and entry.stat().st_mtime < cutoff:
                    Path(entry.path).unlink(missing_ok=True)
                    removed += 1
        return removed

    # Sealed files in the object format, for the upload store's chunks as for objects.
    def _writer(self, key: str, what: str, name: bytes, path: Path, temp_dir: Path,
                durable: bool = True) -> ObjectWriter:
        return ObjectWriter(key, what, name, path, temp_dir, self._wrap, self._segment, durable)

    def _open(self, path: Path, name: bytes, what: str, start: int = 0,
              stop: int | None = None) -> Segments:
        with _io(f"{what}: cannot read it"):
            file = open(path, "rb")
        return _open_sealed(file, name, self._wrap, what, start, stop)


class UploadStore:
    """Uploads still arriving, kept as numbered sealed chunks in root/UPLOAD/, so an upload
    cut by a dropped connection, a restart or kill -9 resumes where it was.

    One design for both wires: the relay's numbered chunks arrive with their index
    (put_chunk, any order, a resent index replaces its chunk); tus appends at an offset
    (append: the next chunk, its bytes at the upload's end). Each chunk is sealed as an
    object is (its own data key, name "chunk:UPLOAD:INDEX") and renamed into place whole, so
    after kill -9 a chunk is whole or absent, and a tus upload's offset is the end of its last
    whole chunk. Chunks are not fsynced (one fsync per 64 KiB chunk would cap an upload at a
    few MB/s): a power cut may lose or tear the last ones, and chunks() then finds them
    failing their tags and removes them, so the sender sends them again (both wires resume
    from what the server says it has). assemble()'s object is fsynced. One writer per upload
    at a time: the relay serialises a room's chunks, tus locks the upload while it appends."""

    def __init__(self, root: str | os.PathLike, objects: ObjectStore) -> None:
        self.root = Path(root)
        self._objects = objects
        with _io(f"upload store {self.root}"):
            make_private_dir(self.root)

    def put_chunk(self, upload_id: str, index: int, data: bytes | bytearray | memoryview) -> None:
        folder = self._folder(upload_id)
        self._check_index(upload_id, index)
        with _io(f"upload {upload_id}"):
            make_private_dir(folder)
        with self._objects._writer(f"{upload_id}.{index}", f"upload {upload_id} chunk {index}",
                                   self._name(upload_id, index), folder / f"{index}.chunk",
                                   folder, durable=False) as w:
            w.write(data)
            w.commit()

    def chunks(self, upload_id: str) -> set[int]:
        """The chunks that verify. Removes what a crash left (a writer's temporary file) and
        any chunk whose tag fails, so that its sender sends it again."""
        whole = set()
        for index, path in self._files(upload_id, clean=True).items():
            try:
                for _ in self._open_chunk(upload_id, index, path):
                    pass
                whole.add(index)
            except TamperedError:
                with _io(f"upload {upload_id}"):
                    path.unlink(missing_ok=True)
        return whole

    def kept(self, upload_id: str) -> dict[int, bytes]:
        """The chunks that verify, opened: the relay's resume after a restart (its room holds
        an upload's chunks in memory until the whole blob is checked)."""
        whole, files = self.chunks(upload_id), self._files(upload_id)
        return {i: b"".join(self._open_chunk(upload_id, i, files[i])) for i in sorted(whole)}

    def offset(self, upload_id: str) -> int:
        """tus's Upload-Offset: the bytes of the chunks that verify, from chunk 0 to the first gap."""
        whole = self.chunks(upload_id)
        files = self._files(upload_id)
        end, index = 0, 0
        while index in whole:
            end += _plain_size(files[index])
            index += 1
        return end

    def append(self, upload_id: str, offset: int, data: bytes | bytearray | memoryview) -> int:
        """tus's PATCH: data goes at offset, which must be the upload's end; the new end."""
        files = self._files(upload_id)
        end, index = 0, 0
        with _io(f"upload {upload_id}"):
            while index in files:
                end += _plain_size(files[index])
                index += 1
        if offset != end:
            raise VrmiError(f"upload {upload_id}: offset {offset}, but it holds {end} bytes")
        size = memoryview(data).nbytes
        if size:
            self.put_chunk(upload_id, index, data)
        return end + size

    def assemble(self, upload_id: str, key: str, count: int | None = None,
                 expect_sha256: str | None = None) -> ObjectInfo:
        """Stream chunks 0..count-1 (None: all, for tus) in order, each verified, into the
        object store at key; then discard the upload. TamperedError names a failing chunk;
        VrmiError a missing or extra one, or a SHA-256 other than expect_sha256."""
        files = self._files(upload_id)
        if count is None:
            count = 0
            while count in files:
                count += 1
        missing = next((i for i in range(count) if i not in files), None)
        if missing is not None:
            raise VrmiError(f"upload {upload_id}: chunk {missing} of {count} is missing")
        extra = max(files, default=-1)
        if extra >= count:
            raise VrmiError(f"upload {upload_id}: holds chunk {extra}, past the {count} expected")
        with self._objects.writer(key) as w:
            for index in range(count):
                for segment in self._open_chunk(upload_id, index, files[index]):
                    w.write(segment)
            info = w.commit(expect_sha256)
        self.discard(upload_id)
        return info

    def discard(self, upload_id: str) -> None:
        """Remove the upload's chunks; nothing if there are none."""
        folder = self._folder(upload_id)
        with _io(f"upload {upload_id}: cannot discard it"):
            if folder.exists():
                shutil.rmtree(folder)
            fsync_dir(self.root)

    def _folder(self, upload_id: str) -> Path:
        return self.root / _check_id(upload_id, "upload id")

    @staticmethod
    def _name(upload_id: str, index: int) -> bytes:
        return f"chunk:{upload_id}:{index}".encode()

    @staticmethod
    def _check_index(upload_id: str, index: int) -> None:
        if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < _MAX_CHUNKS:
            raise VrmiError(f"upload {upload_id}: chunk index {index!r} is not 0 to {_MAX_CHUNKS - 1}")

    def _files(self, upload_id: str, clean: bool = False) -> dict[int, Path]:
        """The chunk files by index; clean: remove temporary files first (none is being written)."""
        folder = self._folder(upload_id)
        files = {}
        with _io(f"upload {upload_id}: cannot list {folder}"):
            if not folder.is_dir():
                return {}
            for entry in os.scandir(folder):
                stem, dot, suffix = entry.name.partition(".")
                if clean and entry.name.endswith(".tmp"):
                    Path(entry.path).unlink(missing_ok=True)
                elif suffix == "chunk" and stem.isdigit() and stem == str(int(stem)):
                    files[int(stem)] = Path(entry.path)
        return files

    def _open_chunk(self, upload_id: str, index: int, path: Path) -> Iterator[bytes]:
        return self._objects._open(path, self._name(upload_id, index),
                                   f"upload {upload_id} chunk {index}")
