"""GET /api/recordings/ID streams, on SQLite and PostgreSQL: a 64 MiB object is served with
the server's peak memory growing far less than its size; one byte range is answered 206 with
the right bytes (across segments, a suffix, to the end), past the end 416; several ranges
the whole; a player's many range requests are one audit event per web session; an object
that fails its tag mid-stream is cut short, never served whole."""

from __future__ import annotations

import hashlib
import random
import re

import aiohttp
import pytest
import sqlalchemy as sa

from test_clinic_server import Browser, add_clinician, new_visit, run
from vrmi.clinic import audit, schema, visits
from vrmi.clinic.objects import HEADER, NONCE, SEGMENT, TAG, new_key

MIB = 1 << 20
SEGMENTS = 64
EBML = b"\x1a\x45\xdf\xa3"


def piece(i: int) -> bytes:
    """The object's i-th MiB (its first bytes a WebM's EBML magic)."""
    data = random.Random(i).randbytes(MIB)
    return EBML + data[4:] if i == 0 else data


def store_video(server, visit_id: str) -> tuple[str, str]:
    """A 64 MiB "video" recording in the visit, written a MiB at a time -> (its id, its key)."""
    key = new_key()
    with server.clinic.objects.writer(key) as w:
        for i in range(SEGMENTS):
            w.write(piece(i))
        info = w.commit()
    with server.clinic.db.session() as s:
        v = s.get_one(schema.Visit, visit_id)
        r = visits.add_recording(s, v, "video", "upload", key, info.sha256, info.size, actor="system")
        return r.id, key


def expected(start: int, stop: int) -> bytes:
    return b"".join(piece(i) for i in range(start // MIB, (stop - 1) // MIB + 1))[
        start % MIB:start % MIB + stop - start]


def rss_kib(field: str) -> int:
    status = open("/proc/self/status").read()
    return int(re.search(rf"^{field}:\s+(\d+) kB", status, re.M).group(1))


async def get(b: Browser, path: str, range_: str | None = None) -> tuple[int, dict, bytes]:
    headers = {"Range": range_} if range_ else {}
    async with b.http.get(b.server.base_url + path, ssl=b.pin, headers=headers) as r:
        return r.status, dict(r.headers), await r.read()


def opened(server, recording_id: str | None, action: str) -> int:
    """How many audit events of action (on the recording, if not None) the trail holds."""
    where = [schema.AuditEvent.action == action]
    if recording_id is not None:
        where.append(schema.AuditEvent.recording_id == recording_id)
    with server.clinic.db.session() as s:
        return s.scalar(sa.select(sa.func.count()).select_from(schema.AuditEvent).where(*where))


def test_recording_streams_in_bounded_memory_and_answers_ranges(tmp_path, database_url):
    size = SEGMENTS * MIB

    async def body(server, b):
        add_clinician(server, "ada")
        add_clinician(server, "ben")
        assert await b.sign_in("ada") == 200
        v = await new_visit(b)
        rid, _ = store_video(server, v["visit"]["id"])
        path = f"/api/recordings/{rid}?view=1"

        # The whole, read as it comes: the server's peak memory barely moves (the threads
        # and TLS of a first request set up before it is measured).
        assert (await get(b, path, "bytes=0-9"))[0] == 206
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # the peak (VmHWM) starts again from what is in use now
        before = rss_kib("VmRSS")
        digest, got = hashlib.sha256(), 0
        async with b.http.get(server.base_url + path, ssl=b.pin) as r:
            assert r.status == 200 and r.headers["Content-Type"] == "video/webm"
            assert r.headers["Accept-Ranges"] == "bytes" and int(r.headers["Content-Length"]) == size
            assert r.headers["Content-Disposition"] == "inline" and r.headers["Cache-Control"] == "no-store"
            async for chunk in r.content.iter_chunked(256 << 10):
                digest.update(chunk)
                got += len(chunk)
        growth_mib = (rss_kib("VmHWM") - before) / 1024
        print(f"served {size >> 20} MiB; peak memory growth {growth_mib:.1f} MiB")
        assert got == size and digest.hexdigest() == hashlib.sha256(expected(0, size)).hexdigest()
        assert growth_mib < 20, f"serving a 64 MiB object grew the peak memory by {growth_mib:.0f} MiB"

        # One range each, as a <video> asks while it seeks.
        for asked, (start, stop) in {"bytes=0-0": (0, 1), f"bytes={MIB - 6}-{MIB + 9}": (MIB - 6, MIB + 10),
                                     "bytes=-100": (size - 100, size), f"bytes={size - 5}-": (size - 5, size),
                                     f"bytes={5 * MIB}-{size + 99}": (5 * MIB, size)}.items():
            status, headers, data = await get(b, path, asked)
            assert status == 206, (asked, status)
            assert headers["Content-Range"] == f"bytes {start}-{stop - 1}/{size}", asked
            assert data == expected(start, stop), asked
        status, headers, _ = await get(b, path, f"bytes={size}-")
        assert status == 416 and headers["Content-Range"] == f"bytes */{size}"
        async with b.http.get(server.base_url + path, ssl=b.pin, headers={"Range": "bytes=0-1,5-6"}) as r:
            assert r.status == 200 and r.content_length == size  # several ranges: the whole
        # Seven requests of one web session: one "view" in the trail; a download is its own.
        assert opened(server, rid, "view_recording") == 1
        status, headers, data = await get(b, f"/api/recordings/{rid}", "bytes=10-19")
        assert status == 206 and data == expected(10, 20)
        assert headers["Content-Disposition"].startswith("attachment")
        assert opened(server, rid, "download_recording") == 1
        with server.clinic.db.session() as s:
            audit.verify(s)

        other = Browser(server, aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)))
        async with other.http:
            assert await other.sign_in("ben") == 200
            status, _, data = await get(other, path, "bytes=0-99")
            assert status == 404 and EBML not in data  # not his patient: as if it did not exist
        assert opened(server, rid, "view_recording") == 1

    run(tmp_path, database_url, body)


def test_tampered_segment_cuts_the_answer_short(tmp_path, database_url):
    async def body(server, b):
        add_clinician(server, "ada")
        assert await b.sign_in("ada") == 200
        v = await new_visit(b)
        rid, key = store_video(server, v["visit"]["id"])
        record = NONCE + SEGMENT + TAG
        with open(server.clinic.objects.path(key), "r+b") as f:
            f.seek(HEADER + 10 * record + 100)  # inside the 11th segment
            byte = f.read(1)
            f.seek(-1, 1)
            f.write(bytes([byte[0] ^ 1]))
        path = f"/api/recordings/{rid}?view=1"
        status, _, data = await get(b, path, "bytes=0-99")
        assert status == 206 and data == expected(0, 100)  # a range before it: authentic bytes
        with pytest.raises(aiohttp.ClientPayloadError):
            await get(b, path)
        assert opened(server, rid, "view_recording") == 1
        assert opened(server, None, "object_tampered") == 1
        with open(server.clinic.objects.path(key), "r+b") as f:
            f.seek(20)  # the wrapped data key
            f.write(b"\0")
        status, _, data = await get(b, path, "bytes=0-99")
        assert status == 500 and b"damaged in storage" in data

    run(tmp_path, database_url, body)
