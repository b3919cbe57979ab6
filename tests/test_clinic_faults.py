"""The clinic's server under bad input and broken storage, as a process (#14, "Bad input"):
a wrong master key or an unreachable database stops `vrmi serve` with one line and writes
nothing; a full disk refuses an upload before it is acknowledged and leaves nothing
half-written; a stored object changed on disk is never served, and the change is audited."""

from __future__ import annotations

import asyncio
import os
import resource
import secrets
import signal
import sys
from pathlib import Path

import pytest
import sqlalchemy as sa

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from clinic_instances import join  # noqa: E402
from clinic_proc import Clinician, ClinicProcess, add_clinician, browser, cli, free_port  # noqa: E402
from test_streaming_server import STREAM  # noqa: E402
from vrmi.clinic import schema  # noqa: E402
from vrmi.clinic.database import Database  # noqa: E402
from vrmi.errors import VrmiError  # noqa: E402
from vrmi.streaming.invitation import tls_for  # noqa: E402
from vrmi.streaming.publisher import Publisher  # noqa: E402

FILE_LIMIT = 3 << 20  # bytes any one file of the server may reach: "the disk is full" past it


def key_file(path: Path) -> Path:
    path.write_text(secrets.token_hex(32) + "\n")
    path.chmod(0o600)
    return path


def listing(folder: Path) -> dict[str, tuple[int, int]]:
    """Every file under folder -> (size, mtime in ns)."""
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file()}


def serve(data: Path, *more: str):
    return cli("serve", "--data", str(data), "--port", str(free_port()), "--no-quic", *more, timeout_s=60)


def test_a_wrong_master_key_stops_the_server_with_one_line_and_writes_nothing(tmp_path):
    data = tmp_path / "data"
    ClinicProcess(data, tmp_path / "serve.log", master_key_file=key_file(tmp_path / "right.key")).stop()
    before = listing(data)
    r = serve(data, "--master-key-file", str(key_file(tmp_path / "other.key")))
    assert r.returncode == 2 and r.stdout == "", r
    assert r.stderr.strip().splitlines() == [
        "vrmi serve: error: master key: it does not open this clinic's data (was it changed?)"]
    assert listing(data) == before


def test_an_unreachable_database_stops_the_server_with_one_line(tmp_path):
    url = f"postgresql://vrmi@127.0.0.1:{free_port()}/clinic"  # nothing listens there
    r = serve(tmp_path / "data", "--database", url)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r
    assert lines[0].startswith("vrmi serve: error: database postgresql+psycopg://vrmi@127.0.0.1:"), lines
    assert "cannot be reached" in lines[0]


def limit_files() -> None:
    # In the server's child before it starts: a write past FILE_LIMIT fails with EFBIG, as a
    # full disk's with ENOSPC (SIGXFSZ ignored, so the write fails rather than the process).
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (FILE_LIMIT, FILE_LIMIT))


async def device_upload(ada: Clinician, devices: Path, blob: bytes) -> dict:
    """A visit the clinician makes, its invitation redeemed by a device that uploads blob as
    the visit's recording -> the visit; the upload's failure raises."""
    server = ada.at
    await ada.sign_in("ada")
    visit = await ada.new_visit("MRN-F")
    joined = await join(visit["invite"], server, devices)
    pub = Publisher(joined, tls_for(joined))
    pub.set_stream(STREAM)
    task = asyncio.create_task(pub.run())
    try:
        await asyncio.wait_for(pub.publish_blob("recording", blob), 30)
    finally:
        pub.stop()
        await task
    return visit


def audit_actions(database_url: str) -> list[str]:
    db = Database(database_url)
    try:
        with db.session() as s:
            return list(s.scalars(sa.select(schema.AuditEvent.action).order_by(schema.AuditEvent.seq)))
    finally:
        db.dispose()


def test_a_full_disk_refuses_the_upload_before_it_is_acknowledged(tmp_path, database_url):
    data = tmp_path / "data"
    add_clinician(data, "ada", database=database_url)
    server = ClinicProcess(data, tmp_path / "serve.log", database=database_url, preexec_fn=limit_files)

    async def main():
        async with browser() as http:
            with pytest.raises(VrmiError, match="could not keep it"):
                await device_upload(Clinician(http, server), tmp_path / "phone",
                                    os.urandom(FILE_LIMIT + (1 << 20)))

    try:
        asyncio.run(main())
        assert server.events("blob_not_kept")
    finally:
        server.stop()
    objects = data / "objects"
    assert [p for p in objects.rglob("*") if p.is_file()] == []  # no object, no writer's .tmp
    # What arrived stays as whole chunks, each sealed, for the upload sent again to resume from.
    assert all(p.suffix == ".chunk" for p in (data / "uploads").rglob("*") if p.is_file())
    actions = audit_actions(database_url)
    assert "redeem_invitation" in actions and "add_recording" not in actions, actions
    server = ClinicProcess(data, tmp_path / "serve.log", database=database_url)

    async def listed():
        async with browser() as http:
            ada = Clinician(http, server)
            await ada.sign_in("ada")
            (p,) = (await ada.ok("GET", "/api/patients"))["patients"]
            (v,) = (await ada.ok("GET", f"/api/patients/{p['id']}/visits"))["visits"]
            assert v["recordings"] == 0

    try:
        asyncio.run(listed())
    finally:
        server.stop()


def test_a_tampered_object_is_never_served_and_is_audited(tmp_path, database_url):
    data = tmp_path / "data"
    add_clinician(data, "ada", database=database_url)
    server = ClinicProcess(data, tmp_path / "serve.log", database=database_url)
    blob = os.urandom(200_000)

    async def main():
        async with browser() as http:
            ada = Clinician(http, server)
            visit = await device_upload(ada, tmp_path / "phone", blob)
            (rec,) = await ada.recordings(visit["visit"])
            status, data_ok = await ada.download(rec["id"])
            assert status == 200 and data_ok == blob
            (stored,) = [p for p in (data / "objects").rglob("*") if p.is_file()]
            raw = bytearray(stored.read_bytes())
            raw[len(raw) // 2] ^= 0x01  # one bit, in the middle of a segment
            stored.write_bytes(bytes(raw))
            status, body = await ada.download(rec["id"])
            assert status == 500 and "damaged in storage" in body["error"], body

    try:
        asyncio.run(main())
        (logged,) = server.events("object_tampered")
        assert logged["level"] == "error"
    finally:
        server.stop()
    assert audit_actions(database_url)[-1] == "object_tampered"
