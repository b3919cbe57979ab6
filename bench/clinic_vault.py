"""The clinic's object store: MB/s of writing (and reading back) N MB through ObjectStore,
AES-256-GCM in 1 MiB segments, against a plain file written the same way (1 MiB writes,
fsync, rename, the folder fsynced), in the same process, the median of a few runs; and the
relay's wire, CHUNK_MB MB in 64 KiB chunks, each its own file (UploadStore.put_chunk against
plain files written the same way: renamed into place, not fsynced).

    .venv/bin/python bench/clinic_vault.py [--mb 256] [--chunk-mb 32] [--runs 5]
                                           [-o out/bench/clinic_vault.json]

Reads come from the page cache, so they measure the decryption, not the disk.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from vrmi.clinic.objects import ObjectStore, UploadStore, new_key
from vrmi.clinic.vault import fsync_dir

PIECE = 1 << 20
CHUNK = 64 << 10
FIGURES = ("upload_mb_per_s_encrypted", "upload_mb_per_s_plain", "download_mb_per_s_encrypted",
           "download_mb_per_s_plain", "chunks_64k_mb_per_s_encrypted", "chunks_64k_mb_per_s_plain")


def _plain_write(folder: Path, piece: bytes, count: int, durable: bool = True) -> Path:
    temp, path = folder / f".{secrets.token_hex(8)}.tmp", folder / secrets.token_hex(16)
    with open(os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600), "wb") as f:
        for _ in range(count):
            f.write(piece)
        f.flush()
        if durable:
            os.fsync(f.fileno())
    os.replace(temp, path)
    if durable:
        fsync_dir(folder)
    return path


def _plain_read(path: Path) -> None:
    buffer = bytearray(PIECE)
    with open(path, "rb") as f:
        while f.readinto(buffer):
            pass


def _encrypted_write(store: ObjectStore, piece: bytes, count: int) -> str:
    with store.writer(new_key()) as w:
        for _ in range(count):
            w.write(piece)
        return w.commit().key


def _encrypted_read(store: ObjectStore, key: str) -> None:
    for _ in store.open(key):
        pass


def _encrypted_chunks(uploads: UploadStore, chunk: bytes, mb: int) -> None:
    upload = new_key()
    for index in range(mb * PIECE // CHUNK):
        uploads.put_chunk(upload, index, chunk)
    uploads.discard(upload)


def _timed(once: Callable[[], object]) -> float:
    start = time.perf_counter()
    once()
    return time.perf_counter() - start


def measure(mb: int = 256, runs: int = 5, folder: Path | None = None, chunk_mb: int = 32) -> dict:
    """The figures, MB/s (MB = 2^20 bytes), each the median of runs; the encrypted and plain
    runs alternate, so the disk's state weighs on both alike."""
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        root = Path(tmp)
        store = ObjectStore(root / "objects", secrets.token_bytes(32))
        plain_folder = root / "plain"
        plain_folder.mkdir()
        piece = secrets.token_bytes(PIECE)
        key, path = _encrypted_write(store, piece, mb), _plain_write(plain_folder, piece, mb)
        uploads, chunk = UploadStore(root / "uploads", store), piece[:CHUNK]
        seconds: dict[str, list[float]] = {name: [] for name in FIGURES}
        for _ in range(runs):
            seconds["upload_mb_per_s_encrypted"].append(
                _timed(lambda: store.delete(_encrypted_write(store, piece, mb))))
            seconds["upload_mb_per_s_plain"].append(
                _timed(lambda: _plain_write(plain_folder, piece, mb).unlink()))
            seconds["download_mb_per_s_encrypted"].append(_timed(lambda: _encrypted_read(store, key)))
            seconds["download_mb_per_s_plain"].append(_timed(lambda: _plain_read(path)))
            # The relay's wire: 64 KiB chunks, each its own file, renamed, not fsynced.
            seconds["chunks_64k_mb_per_s_encrypted"].append(
                _timed(lambda: _encrypted_chunks(uploads, chunk, chunk_mb)))
            seconds["chunks_64k_mb_per_s_plain"].append(_timed(
                lambda: [_plain_write(plain_folder, chunk, 1, durable=False)
                         for _ in range(chunk_mb * PIECE // CHUNK)]))
    return {"mb": mb, "chunk_mb": chunk_mb, "runs": runs, "segment_bytes": PIECE,
            **{name: round((chunk_mb if "chunks" in name else mb) / statistics.median(s), 1)
               for name, s in seconds.items()}}


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mb", type=int, default=256)
    p.add_argument("--chunk-mb", type=int, default=32)
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("-o", "--output", default="out/bench/clinic_vault.json")
    args = p.parse_args(argv)
    figures = measure(args.mb, args.runs, chunk_mb=args.chunk_mb)
    text = json.dumps(figures, indent=2)
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    Path(args.output).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
