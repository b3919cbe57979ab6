"""Backup and restore of a clinic (#14, item 9), with the commands of docs/backup.md: the
database (SQLite's online backup, or pg_dump), then the data folder's objects, certificate
and key check (tar), and the master key kept apart; restored into a fresh data folder and a
fresh database, a fresh server shows the same patients, visits and recordings, the downloads
match, and the audit chain holds. Taken while the server runs, as a clinic would."""

from __future__ import annotations

import asyncio
import contextlib
import os
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from clinic_instances import join  # noqa: E402
from clinic_proc import Clinician, ClinicProcess, add_clinician, browser, cli, store_args  # noqa: E402
from test_clinic_faults import key_file  # noqa: E402
from test_streaming_server import STREAM  # noqa: E402
from vrmi.streaming.invitation import tls_for  # noqa: E402
from vrmi.streaming.publisher import Publisher  # noqa: E402


def back_up_database(url: str, to: Path, postgres_bin: Path | None) -> None:
    if url.startswith("sqlite:///"):
        # SQLite's online backup: a consistent copy while the server writes.
        with contextlib.closing(sqlite3.connect(url.removeprefix("sqlite:///"))) as src, \
                contextlib.closing(sqlite3.connect(to / "clinic.db")) as dst:
            src.backup(dst)
        return
    with open(to / "clinic.dump", "wb") as out:
        subprocess.run([str(postgres_bin / "pg_dump"), "--format=custom", "--dbname", url],
                       stdout=out, check=True)


def restore_database(backup: Path, url: str, postgres_bin: Path | None) -> None:
    if url.startswith("sqlite:///"):
        shutil.copyfile(backup / "clinic.db", url.removeprefix("sqlite:///"))
        return
    with open(backup / "clinic.dump", "rb") as dump:
        subprocess.run([str(postgres_bin / "pg_restore"), "--no-owner", "--exit-on-error",
                        "--dbname", url], stdin=dump, check=True)


async def make_records(server: ClinicProcess, phones: Path) -> dict:
    """Two patients, a visit each, a recording uploaded by each patient's device -> what the
    clinician sees: {patient id: {visit id: {recording id: bytes}}}."""
    seen: dict = {}
    async with browser() as http:
        ada = Clinician(http, server)
        await ada.sign_in("ada")
        for i in range(2):
            visit = await ada.new_visit(f"MRN-{i}")
            joined = await join(visit["invite"], server, phones / str(i))
            pub = Publisher(joined, tls_for(joined))
            pub.set_stream(STREAM)
            task = asyncio.create_task(pub.run())
            await asyncio.wait_for(pub.publish_blob("recording", os.urandom(150_000 + i)), 30)
            pub.stop()
            await task
        seen = await what_is_seen(ada)
    return seen


async def what_is_seen(ada: Clinician) -> dict:
    seen: dict = {}
    for p in (await ada.ok("GET", "/api/patients"))["patients"]:
        seen[p["id"]] = {}
        for v in (await ada.ok("GET", f"/api/patients/{p['id']}/visits"))["visits"]:
            seen[p["id"]][v["id"]] = {r["id"]: (await ada.download(r["id"]))[1]
                                      for r in await ada.recordings(v["id"])}
    return seen


def test_backup_restored_into_a_fresh_server_shows_the_same_records(tmp_path, database_url, request):
    pg = (request.getfixturevalue("postgres_cluster").bin
          if database_url.startswith("postgresql") else None)
    data, backup, key = tmp_path / "data", tmp_path / "backup", key_file(tmp_path / "master.key")
    backup.mkdir()
    add_clinician(data, "ada", database=database_url)
    server = ClinicProcess(data, tmp_path / "serve.log", database=database_url, master_key_file=key)
    try:
        before = asyncio.run(make_records(server, tmp_path / "phones"))
        # While it runs: the database first, then the files (an object is stored before its
        # recording's row, so every row of the copy finds its object).
        back_up_database(database_url, backup, pg)
        subprocess.run(["tar", "-C", str(data), "-czf", str(backup / "files.tar.gz"),
                        "objects", "tls", "keycheck"], check=True)
    finally:
        server.stop()
    assert sum(len(recs) for visits in before.values() for recs in visits.values()) == 2

    fresh_data = tmp_path / "restored"
    fresh_url = (request.getfixturevalue("postgres_cluster").new_database() if pg
                 else f"sqlite:///{tmp_path / 'restored.db'}")
    fresh_data.mkdir(mode=0o700)
    subprocess.run(["tar", "-C", str(fresh_data), "-xzf", str(backup / "files.tar.gz")], check=True)
    restore_database(backup, fresh_url, pg)
    again = ClinicProcess(fresh_data, tmp_path / "restored.log", database=fresh_url, master_key_file=key)
    try:
        assert again.fingerprint == server.fingerprint  # the patients' links still pin it

        async def after():
            async with browser() as http:
                ada = Clinician(http, again)
                await ada.sign_in("ada")
                return await what_is_seen(ada)

        assert asyncio.run(after()) == before
    finally:
        again.stop()
    r = cli("audit", "verify", *store_args(fresh_data, fresh_url))
    assert r.returncode == 0 and "the chain holds" in r.stdout, r
