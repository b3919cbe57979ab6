"""The clinic's server, issue 14's figures for the record: out/bench/clinic.json.

    .venv/bin/python bench/clinic.py [--restarts 2] [--walks 3] [--frames 200] [-o out/bench/clinic.json]

- restart_kept_all: bench/crash.py's crash_serve, --restarts kills -9 of `vrmi serve` while an
  upload to it has chunks on its disk, each restarted on the same data and port: true when
  after every restart everything acknowledged is there and the upload resumed and finished
  (the session: tests/test_streaming_server.py's pose session, a 2 MB texture).
- upload_mb_per_s_encrypted / _plain: bench/clinic_vault.py's measure (the object store
  against plain files written the same way, same run), and their ratio.
- signin_ms_median: accounts.median_sign_in_ms (argon2id at the library's defaults).
- recordings_listed_per_s, per backend (SQLite in a file; PostgreSQL: the tests' throwaway
  cluster, fsync off): 1,000 patients of one clinician, a visit each, 10,000 recordings
  (bulk inserts); a walk is what the doctor's page asks: the patient list in pages of 500,
  then each patient's visits and each visit's recordings, each call its own transaction with
  its access check and audit event, as the API runs them. The median of --walks walks,
  against one plain SELECT of the same recordings (no access check, no audit) as baseline.
- audit_events_verified: audit.verify over the events those walks made (SQLite), chain holding.
- access_matrix_cases: len(tests/test_clinic_access.py's CASES).
- cross_instance_latency_ms_median / same_instance_latency_ms_median: bench/clinic_instances.py,
  two server processes on one PostgreSQL and one nats-server; in_process: bench/clinic_broker.py's
  relays in one process, the same paths.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import secrets
import statistics
import sys
import tempfile
import time
from pathlib import Path

import sqlalchemy as sa

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "tests"))

from vrmi.clinic import accounts, audit, schema, visits  # noqa: E402
from vrmi.clinic.access import actor, session  # noqa: E402
from vrmi.clinic.database import Database  # noqa: E402
from vrmi.clinic.fields import PATIENT_NAME  # noqa: E402
from vrmi.clinic.vault import Sealer  # noqa: E402

PATIENTS, RECORDINGS_EACH, PAGE = 1000, 10, 500


def fill(db: Database, sealer: Sealer) -> str:
    """One clinician's 1,000 patients (names sealed), a visit each, 10 recordings a visit, in
    bulk -> the clinician's username."""
    with db.session() as s:
        c = accounts.add_clinician(s, "lister", "Dr Lister", secrets.token_urlsafe(16))
        patients = [{"id": schema.new_id("P"), "owner_id": c.id, "reference": f"MRN-{i}",
                     "name_sealed": sealer.seal_text(f"Patient {i}", PATIENT_NAME)} for i in range(PATIENTS)]
        s.execute(sa.insert(schema.Patient), patients)
        vs = [{"id": schema.new_id("V"), "patient_id": p["id"], "clinician_id": c.id} for p in patients]
        s.execute(sa.insert(schema.Visit), vs)
        s.execute(sa.insert(schema.Recording), [
            {"id": schema.new_id("R"), "visit_id": v["id"], "kind": "recording", "source": "upload",
             "object_key": secrets.token_hex(16), "sha256": "0" * 64, "size": 1000}
            for v in vs for _ in range(RECORDINGS_EACH)])
        return c.username


def walk(db: Database, sealer: Sealer, username: str) -> int:
    """The patient list page by page, then every patient's visits and recordings, one
    transaction a call as the API's routes -> recordings listed."""
    with db.session() as s:
        c = s.scalars(sa.select(schema.Clinician).where(schema.Clinician.username == username)).one()
    listed, offset = 0, 0
    while True:
        with session(db) as s:
            page = visits.list_patients(s, sealer, c, limit=PAGE, offset=offset)
        offset += len(page)
        for p in page:
            with session(db) as s:
                vs = visits.list_visits(s, c, p.id)
            for v in vs:
                with session(db) as s:
                    listed += len(visits.list_recordings(s, v, actor=actor(c)))
        if len(page) < PAGE:
            return listed


def plain_select(db: Database) -> int:
    with db.session() as s:
        return len(s.execute(sa.select(schema.Recording.id, schema.Recording.kind, schema.Recording.size)
                             .join(schema.Visit).join(schema.Patient)).all())


def listing(url: str, walks: int) -> dict:
    db = Database(url)
    db.migrate()
    sealer = Sealer(secrets.token_bytes(32))
    try:
        username = fill(db, sealer)
        per_s, base = [], []
        for _ in range(walks):
            t0 = time.perf_counter()
            n = walk(db, sealer, username)
            per_s.append(n / (time.perf_counter() - t0))
            t0 = time.perf_counter()
            m = plain_select(db)
            base.append(m / (time.perf_counter() - t0))
        assert n == m == PATIENTS * RECORDINGS_EACH, (n, m)
        with db.session() as s:
            verdict = audit.verify(s)
        assert verdict.broken_at is None, verdict
        return {"recordings_listed_per_s": round(statistics.median(per_s)),
                "plain_select_per_s": round(statistics.median(base)),
                "ratio_to_plain": round(statistics.median(per_s) / statistics.median(base), 4),
                "audit_events": verdict.events}
    finally:
        db.dispose()


def restart(work: Path, runs: int) -> dict:
    import crash
    from test_streaming_server import pose_session

    session = work / "session.mcap"
    pose_session(session)
    r = asyncio.run(crash.crash_serve(session, work, runs, random.Random(0), mid_upload=True))
    return {k: v for k, v in r.items() if k != "runs"} | {
        "chunks_kept": [run.get("chunks_kept") for run in r["runs"]]}


def latency(frames: int) -> dict:
    import clinic_broker
    import clinic_instances

    processes = clinic_instances.measure_processes(frames)
    return {**processes, "in_process": clinic_broker.measure_in_process(frames, 30.0)}


def measure(args) -> dict:
    import clinic_vault
    import test_clinic_access
    from services.postgres import Cluster

    figures: dict = {}
    with tempfile.TemporaryDirectory() as folder:
        work = Path(folder)
        kept = restart(work, args.restarts)
        figures["restart_kept_all"] = kept["kept_all"]
        vault = clinic_vault.measure(mb=args.mb, runs=3, folder=work, chunk_mb=16)
        figures["upload_mb_per_s_encrypted"] = vault["upload_mb_per_s_encrypted"]
        figures["upload_mb_per_s_plain"] = vault["upload_mb_per_s_plain"]
        figures["upload_encrypted_to_plain"] = round(vault["upload_mb_per_s_encrypted"]
                                                     / vault["upload_mb_per_s_plain"], 3)
        db = Database(f"sqlite:///{work / 'signin.db'}")
        db.migrate()
        signin_ms = accounts.median_sign_in_ms(db, Sealer(secrets.token_bytes(32)))
        figures["signin_ms_median"] = round(signin_ms, 1)
        db.dispose()
        sqlite = listing(f"sqlite:///{work / 'listing.db'}", args.walks)
    cluster = Cluster()
    try:
        postgresql = listing(cluster.new_database(), args.walks)
    finally:
        cluster.stop()
    figures["recordings_listed_per_s"] = {"sqlite": sqlite["recordings_listed_per_s"],
                                          "postgresql": postgresql["recordings_listed_per_s"]}
    figures["audit_events_verified"] = sqlite["audit_events"]
    figures["access_matrix_cases"] = len(test_clinic_access.CASES)
    lat = latency(args.frames)
    figures["cross_instance_latency_ms_median"] = lat["cross_instance_latency_ms_median"]
    figures["same_instance_latency_ms_median"] = lat["same_instance_latency_ms_median"]
    figures["details"] = {"restart": kept, "vault": vault, "latency": lat,
                          "listing": {"sqlite": sqlite, "postgresql": postgresql}}
    return figures


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--restarts", type=int, default=2, help="kills -9 of vrmi serve mid-upload")
    ap.add_argument("--walks", type=int, default=3, help="timed walks of the patient list")
    ap.add_argument("--frames", type=int, default=200, help="pose frames timed across instances")
    ap.add_argument("--mb", type=int, default=64, help="MB written per upload run of the object store")
    ap.add_argument("-o", "--output", type=Path, default=ROOT / "out/bench/clinic.json")
    args = ap.parse_args()
    figures = measure(args)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(figures, indent=2) + "\n")
    print(json.dumps({k: v for k, v in figures.items() if k != "details"}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
