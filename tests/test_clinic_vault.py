"""The encrypted object store, the upload store and the master key check (vrmi.clinic.objects,
vrmi.clinic.vault): real files in a temporary folder, a real child process killed with -9."""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import stat
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import pytest

from vrmi.clinic.objects import HEADER, NONCE, TAG, ObjectStore, UploadStore, new_key
from vrmi.clinic.vault import TamperedError, check_master_key
from vrmi.errors import VrmiError

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
SEG = 64  # small segments: many of them in a few hundred bytes


def store(tmp_path: Path, master: bytes = KEY, segment: int = SEG) -> ObjectStore:
    return ObjectStore(tmp_path / "objects", master, segment_size=segment)


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def records(path: Path, segment: int = SEG) -> tuple[bytes, list[bytes]]:
    """An object file's header and its segment records."""
    raw = path.read_bytes()
    size = NONCE + segment + TAG
    return raw[:HEADER], [raw[i:i + size] for i in range(HEADER, len(raw), size)]


@pytest.mark.parametrize("size", [0, 1, SEG - 1, SEG, SEG + 1, 3 * SEG, 3 * SEG + 7])
def test_round_trip_small_and_multi_segment(tmp_path: Path, size: int) -> None:
    s = store(tmp_path)
    data = os.urandom(size)
    info = s.put("obj-round-trip", data)
    assert (info.key, info.size, info.sha256) == ("obj-round-trip", size, hashlib.sha256(data).hexdigest())
    assert s.read("obj-round-trip") == data and s.size("obj-round-trip") == size
    segments = list(s.open("obj-round-trip"))
    assert all(len(p) == SEG for p in segments[:-1]) and len(segments) == max(1, -(-size // SEG))
    # The plaintext is nowhere in the file.
    if size >= 16:
        assert data[:16] not in s.path("obj-round-trip").read_bytes()


def test_streamed_writes_of_any_sizes_equal_one_put(tmp_path: Path) -> None:
    s = ObjectStore(tmp_path / "objects", KEY)  # the default 1 MiB segments
    data = os.urandom(5 * (1 << 20) // 2)
    with s.writer("obj-streamed") as w:
        for start, end in [(0, 1), (1, 1 << 20), (1 << 20, 3 << 20), (3 << 20, len(data))]:
            w.write(memoryview(data)[start:end])
        info = w.commit(expect_sha256=hashlib.sha256(data).hexdigest())
    assert info.size == len(data) and s.read("obj-streamed") == data
    assert [len(p) for p in s.open("obj-streamed")] == [1 << 20, 1 << 20, len(data) - (2 << 20)]


def test_one_flipped_bit_anywhere_is_detected_and_nothing_of_its_segment_comes_out(
        tmp_path: Path) -> None:
    s = store(tmp_path)
    data = os.urandom(3 * SEG + 10)
    s.put("obj-flipped", data)
    path = s.path("obj-flipped")
    original = path.read_bytes()
    want = [data[i:i + SEG] for i in range(0, len(data), SEG)]
    for at in range(len(original)):
        damaged = bytearray(original)
        damaged[at] ^= 0x10
        path.write_bytes(damaged)
        got = []
        with pytest.raises(TamperedError, match="object obj-flipped: "):
            for segment in s.open("obj-flipped"):
                got.append(segment)
        # Only segments before the damaged one come out (none if the header is damaged).
        bad = -1 if at < HEADER else (at - HEADER) // (NONCE + SEG + TAG)
        assert got == want[:max(bad, 0)], at


@pytest.mark.parametrize("cut", [1, NONCE + TAG, NONCE + SEG + TAG, 2 * (NONCE + SEG + TAG), 2])
def test_a_truncated_or_extended_object_is_detected(tmp_path: Path, cut: int) -> None:
    s = store(tmp_path)
    s.put("obj-truncated", os.urandom(3 * SEG))
    path = s.path("obj-truncated")
    raw = path.read_bytes()
    path.write_bytes(raw[:-cut])  # cut 2 * record: what is left ends at a whole segment
    with pytest.raises(TamperedError, match="obj-truncated"):
        s.read("obj-truncated")
    path.write_bytes(raw + raw[-cut:])
    with pytest.raises(TamperedError, match="obj-truncated"):
        s.read("obj-truncated")
    path.write_bytes(raw[:HEADER - 1])
    with pytest.raises(TamperedError, match="header"):
        s.read("obj-truncated")


def test_segments_swapped_or_taken_from_another_object_are_detected(tmp_path: Path) -> None:
    s = store(tmp_path)
    s.put("obj-one-aaaa", os.urandom(3 * SEG))
    s.put("obj-two-bbbb", os.urandom(3 * SEG))
    path = s.path("obj-one-aaaa")
    header, recs = records(path)
    path.write_bytes(header + recs[1] + recs[0] + recs[2])
    with pytest.raises(TamperedError, match="obj-one-aaaa: segment 0"):
        s.read("obj-one-aaaa")
    _, others = records(s.path("obj-two-bbbb"))
    path.write_bytes(header + recs[0] + others[1] + recs[2])
    with pytest.raises(TamperedError, match="obj-one-aaaa: segment 1"):
        s.read("obj-one-aaaa")


def test_an_object_file_copied_over_another_key_is_detected(tmp_path: Path) -> None:
    s = store(tmp_path)
    s.put("obj-source-1", b"patient A's recording")
    s.put("obj-target-2", b"patient B's recording")
    shutil.copyfile(s.path("obj-source-1"), s.path("obj-target-2"))
    with pytest.raises(TamperedError, match="object obj-target-2: its header"):
        s.read("obj-target-2")


def test_a_wrong_master_key_opens_nothing(tmp_path: Path) -> None:
    store(tmp_path).put("obj-secret-1", b"x" * 100)
    with pytest.raises(TamperedError, match="obj-secret-1"):
        store(tmp_path, OTHER_KEY).read("obj-secret-1")


def test_master_key_check_refuses_another_key_at_start(tmp_path: Path) -> None:
    data = tmp_path / "data"
    check_master_key(data, KEY)  # first start: makes the check
    assert mode(data) == 0o700 and mode(data / "keycheck") == 0o600
    check_master_key(data, KEY)
    with pytest.raises(VrmiError) as e:
        check_master_key(data, OTHER_KEY)
    assert str(e.value) == "master key: it does not open this clinic's data (was it changed?)"
    (data / "keycheck").write_bytes(b"short")
    with pytest.raises(VrmiError, match="does not open"):
        check_master_key(data, KEY)


def test_files_are_0600_and_folders_0700(tmp_path: Path) -> None:
    s = store(tmp_path)
    s.put("obj-modes-1", b"data")
    uploads = UploadStore(tmp_path / "uploads", s)
    uploads.put_chunk("U-modes-01", 0, b"chunk")
    path = s.path("obj-modes-1")
    assert mode(path) == 0o600
    assert {mode(d) for d in (s.root, path.parent, s.root / ".tmp")} == {0o700}
    chunk_folder = tmp_path / "uploads" / "U-modes-01"
    assert mode(chunk_folder) == 0o700 and mode(tmp_path / "uploads") == 0o700
    assert {mode(p) for p in chunk_folder.iterdir()} == {0o600}


@pytest.mark.parametrize("key", ["../../etc/passwd", "a/b/cdefghij", ".hidden-key", "short",
                                 "", "x" * 129, "key with space"])
def test_keys_are_ids_not_paths(tmp_path: Path, key: str) -> None:
    s = store(tmp_path)
    with pytest.raises(VrmiError, match="not an id"):
        s.put(key, b"x")
    with pytest.raises(VrmiError, match="not an id"):
        UploadStore(tmp_path / "uploads", s).put_chunk(key, 0, b"x")
    assert [p for p in tmp_path.rglob("*") if not p.is_dir()] == [] and len(new_key()) == 32


def test_abort_a_failing_writer_or_a_wrong_digest_leaves_nothing(tmp_path: Path) -> None:
    s = store(tmp_path)
    with pytest.raises(RuntimeError):
        with s.writer("obj-aborted") as w:
            w.write(b"half of it")
            raise RuntimeError("the connection dropped")
    with pytest.raises(VrmiError, match="SHA-256"):
        with s.writer("obj-wrong-digest") as w:
            w.write(b"what arrived")
            w.commit(expect_sha256=hashlib.sha256(b"what was sent").hexdigest())
    assert not s.exists("obj-aborted") and not s.exists("obj-wrong-digest")
    assert list((s.root / ".tmp").iterdir()) == []
    s.put("obj-once-only", b"1")
    with pytest.raises(VrmiError, match="already stored"):
        s.put("obj-once-only", b"2")


def test_delete_removes_the_file(tmp_path: Path) -> None:
    s = store(tmp_path)
    s.put("obj-deleted", b"to be erased")
    path = s.path("obj-deleted")
    assert s.delete("obj-deleted") and not path.exists() and not s.exists("obj-deleted")
    assert not s.delete("obj-deleted")
    with pytest.raises(VrmiError, match="object obj-deleted: cannot read it"):
        s.read("obj-deleted")


def test_sweep_removes_only_idle_temporary_files(tmp_path: Path) -> None:
    s = store(tmp_path)
    idle, live = s.root / ".tmp" / ".idle.tmp", s.root / ".tmp" / ".live.tmp"
    idle.write_bytes(b"left by a killed writer")
    live.write_bytes(b"being written")
    os.utime(idle, (time.time() - 7200, time.time() - 7200))
    assert s.sweep(idle_s=3600) == 1 and not idle.exists() and live.exists()


def test_relay_chunks_in_any_order_assemble_in_order(tmp_path: Path) -> None:
    s = store(tmp_path)
    uploads = UploadStore(tmp_path / "uploads", s)
    parts = [os.urandom(n) for n in (SEG * 2, 1, 0, SEG + 3)]
    for index in (3, 0, 2, 1, 3):  # 3 sent twice: the second replaces the first
        uploads.put_chunk("U-relay-01", index, parts[index])
    assert uploads.chunks("U-relay-01") == {0, 1, 2, 3}
    with pytest.raises(VrmiError, match="chunk 4 of 5 is missing"):
        uploads.assemble("U-relay-01", "obj-relay-1", 5)
    with pytest.raises(VrmiError, match="holds chunk 3, past the 3 expected"):
        uploads.assemble("U-relay-01", "obj-relay-1", 3)
    whole = b"".join(parts)
    info = uploads.assemble("U-relay-01", "obj-relay-1", 4, hashlib.sha256(whole).hexdigest())
    assert info.size == len(whole) and s.read("obj-relay-1") == whole
    assert not (tmp_path / "uploads" / "U-relay-01").exists() and uploads.chunks("U-relay-01") == set()


def test_a_chunk_moved_to_another_index_or_upload_is_detected(tmp_path: Path) -> None:
    s = store(tmp_path)
    uploads = UploadStore(tmp_path / "uploads", s)
    for upload in ("U-first-01", "U-second-2"):
        for index in (0, 1):
            uploads.put_chunk(upload, index, f"{upload} {index}".encode())
    first, second = tmp_path / "uploads" / "U-first-01", tmp_path / "uploads" / "U-second-2"
    shutil.copyfile(first / "0.chunk", first / "1.chunk")
    shutil.copyfile(first / "0.chunk", second / "0.chunk")
    with pytest.raises(TamperedError, match="upload U-first-01 chunk 1"):
        uploads.assemble("U-first-01", "obj-moved-1", 2)
    assert not s.exists("obj-moved-1")
    assert uploads.chunks("U-first-01") == {0} and uploads.chunks("U-second-2") == {1}


def test_tus_appends_at_the_offset_and_resume_from_the_last_whole_chunk(tmp_path: Path) -> None:
    s = store(tmp_path)
    uploads = UploadStore(tmp_path / "uploads", s)
    data = os.urandom(500)
    assert uploads.offset("T-tus-0001") == 0
    assert uploads.append("T-tus-0001", 0, data[:200]) == 200
    assert uploads.append("T-tus-0001", 200, data[200:200]) == 200  # an empty PATCH
    with pytest.raises(VrmiError, match="offset 100, but it holds 200 bytes"):
        uploads.append("T-tus-0001", 100, data[100:300])
    assert uploads.append("T-tus-0001", 200, data[200:350]) == 350
    # A crash while the third append was written: its temporary file, half a chunk.
    folder = tmp_path / "uploads" / "T-tus-0001"
    (folder / ".torn.tmp").write_bytes((folder / "1.chunk").read_bytes()[:90])
    assert uploads.offset("T-tus-0001") == 350 and not (folder / ".torn.tmp").exists()
    assert uploads.append("T-tus-0001", 350, data[350:]) == 500
    assert uploads.assemble("T-tus-0001", "obj-tus-1").size == 500 and s.read("obj-tus-1") == data


def test_a_torn_chunk_file_is_ignored_and_removed(tmp_path: Path) -> None:
    s = store(tmp_path)
    uploads = UploadStore(tmp_path / "uploads", s)
    for index in range(3):
        uploads.put_chunk("U-torn-001", index, os.urandom(3 * SEG))
    torn = tmp_path / "uploads" / "U-torn-001" / "1.chunk"
    torn.write_bytes(torn.read_bytes()[:HEADER + NONCE + SEG + TAG])
    assert uploads.chunks("U-torn-001") == {0, 2} and not torn.exists()
    assert uploads.offset("U-torn-001") == 3 * SEG


CHILD = """
import sys
from vrmi.clinic.objects import ObjectStore, UploadStore
uploads = UploadStore(sys.argv[1] + "/uploads", ObjectStore(sys.argv[1] + "/objects", bytes(range(32))))
for i in range(100):
    print(i, flush=True)
    uploads.put_chunk("U-killed-01", i, i.to_bytes(4, "big") * (1 << 20))
"""


def chunk(i: int) -> bytes:
    return i.to_bytes(4, "big") * (1 << 20)


def test_kill_9_while_writing_chunks_leaves_only_whole_chunks_and_resumes(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src")}
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(tmp_path)], stdout=subprocess.PIPE,
                             env=env, text=True)
    assert child.stdout is not None
    for line in child.stdout:
        if line.strip() == "4":  # chunks 0..3 written, chunk 4 under way
            break
    time.sleep(0.005)
    os.kill(child.pid, signal.SIGKILL)
    child.wait(10)
    assert child.returncode == -signal.SIGKILL
    uploads = UploadStore(tmp_path / "uploads", ObjectStore(tmp_path / "objects", KEY))
    whole = uploads.chunks("U-killed-01")
    assert len(whole) >= 4 and whole == set(range(len(whole)))
    assert not [p for p in (tmp_path / "uploads" / "U-killed-01").iterdir() if p.suffix != ".chunk"]
    for i in range(len(whole), 8):  # the sender resumes from the first missing chunk
        uploads.put_chunk("U-killed-01", i, chunk(i))
    info = uploads.assemble("U-killed-01", "obj-killed-1", 8)
    assert info.sha256 == hashlib.sha256(b"".join(chunk(i) for i in range(8))).hexdigest()


def test_memory_stays_flat_for_a_200_mb_streamed_object(tmp_path: Path) -> None:
    s = ObjectStore(tmp_path / "objects", KEY)
    piece = bytearray(os.urandom(1 << 20))
    want = hashlib.sha256()
    tracemalloc.start()
    try:
        with s.writer("obj-large-1") as w:
            for i in range(200):
                piece[:4] = i.to_bytes(4, "big")
                want.update(piece)
                w.write(piece)
            info = w.commit()
        _, write_peak = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        got = hashlib.sha256()
        for segment in s.open("obj-large-1"):
            got.update(segment)
        _, read_peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert info.size == 200 << 20 and got.hexdigest() == want.hexdigest() == info.sha256
    assert write_peak < 8 << 20 and read_peak < 8 << 20, (write_peak, read_peak)


def test_the_throughput_bench_reports_both_figures(tmp_path: Path) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    try:
        from clinic_vault import measure
    finally:
        sys.path.pop(0)
    figures = measure(mb=4, runs=1, folder=tmp_path, chunk_mb=1)
    assert figures["upload_mb_per_s_encrypted"] > 0 and figures["upload_mb_per_s_plain"] > 0
    assert figures["chunks_64k_mb_per_s_encrypted"] > 0 and list(tmp_path.iterdir()) == []
