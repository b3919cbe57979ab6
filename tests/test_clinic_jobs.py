"""Processing jobs for real (#15 item 5): an uploaded video becomes a session recording of
its visit, in the server's own process pool and on a Dask cluster started here (a scheduler
and two `vrmi worker` processes over mutual TLS, one killed mid-job); a video that cannot
give a session fails with its reason in plain words and is kept; a restart runs again what
a stopped server left processing, and never stores a result twice.

The videos: the rendered 2 s sample (a real hand video, see conftest's sample), and handless,
dark, short and non-video files made here. Jobs run with the texture off (detection and fit
only, a few seconds each) but in test_a_job_stores_the_texture_for_the_doctor, which runs
the whole pipeline once, on SQLite only: it takes ~15 s on this CPU and its database work is
the same as the others', which run on both backends (the cluster's test: PostgreSQL only).
"""

from __future__ import annotations

import asyncio
import hashlib
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import sqlalchemy as sa

from test_clinic_server import Browser, add_clinician, browser_session
from vrmi.clinic import jobs, schema, visits
from vrmi.clinic.objects import new_key
from vrmi.clinic.pools import check_scheduler
from vrmi.clinic.server import ClinicServer
from vrmi.errors import VrmiError
from vrmi.pipeline.upload import prepare_upload
from vrmi.recording import open_session

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from clinic_jobs import (  # noqa: E402
    FAST,
    audited,
    config,
    distributed_run,
    ended,
    job_row,
    new_visit,
    reencoded,
    until,
    upload,
)


def video(tmp_path: Path, name: str, frames, fps: float = 30.0) -> bytes:
    path = tmp_path / f"{name}.mp4"
    out = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), fps, (320, 240))
    for image in frames:
        out.write(image)
    out.release()
    return path.read_bytes()


def handless(n: int) -> list[np.ndarray]:
    """Bright, textured frames that move, with nothing like a hand."""
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.integers(0, 255, (240, 640, 3), dtype=np.uint8), (31, 31), 0)
    return [np.ascontiguousarray(base[:, 4 * i % 320:][:, :320]) for i in range(n)]


def serve(tmp_path, database_url, body, **more):
    async def main():
        server = ClinicServer(config(tmp_path, database_url, **more))
        await server.start()
        try:
            # The pool's processes load the pipeline first (a minute or more on a loaded
            # machine): the time below is the jobs', not a cold process's (pools.LocalPool).
            assert await server.jobs.pool.warm(300), "the job pool's processes did not start"
            async with browser_session() as http:
                return await asyncio.wait_for(body(server, Browser(server, http)), 150)
        finally:
            await server.stop()

    return asyncio.run(main())


def test_a_video_becomes_a_session_of_its_visit(tmp_path, database_url, sample):
    async def body(server, b):
        add_clinician(server, "ada")
        assert await b.sign_in("ada") == 200
        vid = new_visit(server)
        rid = upload(server, vid, (sample / "video.mp4").read_bytes())
        job = await server.video_uploaded(rid, FAST | {"hand_length_mm": 182.0})
        assert job["state"] == "queued" and job["recording"] == rid
        again = await server.video_uploaded(rid, FAST)  # the upload's end reported twice
        assert again["id"] == job["id"]
        seen = []  # the clinician's view while it runs, as the page polls it
        while True:
            status, visit = await b.call("GET", f"/api/visits/{vid}")
            assert status == 200
            (shown,) = visit["jobs"]
            seen.append((shown["state"], shown["progress"], visit["visit"]["state"]))
            if shown["state"] in ("ready", "failed"):
                break
            await asyncio.sleep(0.1)
        assert shown["state"] == "ready", shown
        steps = [p for state, p, _ in seen if state == "processing"]
        assert len(set(steps)) >= 3 and steps == sorted(steps) and 0 < steps[-1] < 1
        assert {v for *_, v in seen[:-1]} == {"processing"}
        # The visit is ready with its job: PostgreSQL (read committed) may read the visit's row
        # before the job's end commits and the job after, within the one request; the next shows it.
        if visit["visit"]["state"] != "ready":
            status, visit = await b.call("GET", f"/api/visits/{vid}")
        assert visit["visit"]["state"] == "ready"
        assert shown["progress"] == 1.0 and shown["error"] is None and shown["worker"] == "local"
        results = {r["kind"]: r for r in visit["recordings"] if r["source"] == "job"}
        result = results["session"]
        assert result["id"] == shown["result"] and {"recording", "model"} <= set(results)
        assert {r["parent_id"] for r in results.values()} == {rid}
        assert result["duration_s"] == pytest.approx(2.0)
        status, data = await b.call("GET", f"/api/recordings/{result['id']}")
        assert status == 200
        (tmp_path / "s.mcap").write_bytes(data)
        s = open_session(tmp_path / "s.mcap")
        assert len(s) == 60 and s.header.side == "right" and s.tracked.mean() > 0.9
        assert s.hand_header().scale_source == "user-hand-length"
        # Beside it, the page's blobs of that session (as vrmi upload sends them), which the
        # visit's room holds with the joints they are bound with: the doctor's page plays it.
        sent = prepare_upload(tmp_path / "s.mcap").blobs
        assert {k: hashlib.sha256(v).hexdigest() for k, v in sent.items()} == \
            {k: r["sha256"] for k, r in results.items() if k != "session"}
        room = server.registry.open_room(vid)
        assert room.blobs["recording"].digest == results["recording"]["sha256"]
        assert room.stream is not None and len(room.stream["moving"]) > 0
        actions = [(actor, action) for actor, action, _ in audited(server, vid)]
        for step in ("job_queued", "job_started", "add_recording", "job_finished"):
            assert ("system", step) in actions, actions
        # No plaintext copy of the video is left behind.
        assert list((tmp_path / "data" / "jobs").iterdir()) == []

    serve(tmp_path, database_url, body)


def test_a_job_stores_the_texture_for_the_doctor(tmp_path, sample):
    # The sample at 15 fps: the same palm and back, half the frames to refine and fuse.
    data = reencoded((sample / "video.mp4").read_bytes(), tmp_path, every=2)

    async def body(server, b):
        vid = new_visit(server)
        rid = upload(server, vid, data)
        job = await ended(server, (await server.video_uploaded(rid))["id"], 150)
        assert job.state == "ready", job.error
        with server.clinic.db.session() as s:
            key = s.get(schema.Recording, job.result_id).object_key
        (tmp_path / "s.mcap").write_bytes(server.clinic.objects.read(key))
        (_, meta, png), = open_session(tmp_path / "s.mcap").blobs("/vrmi/texture")
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and meta["coverage"]["total"] > 0.5

    serve(tmp_path, f"sqlite:///{tmp_path / 'clinic.db'}", body)


def test_a_video_that_gives_no_session_fails_in_plain_words_and_is_kept(tmp_path, database_url, sample):
    cases = {  # what the patient sent -> the reason, and words the sentence must hold
        "no_hand": (video(tmp_path, "grey", handless(45)), FAST, "No hand could be seen"),
        "too_dark": (video(tmp_path, "black", [np.zeros((240, 320, 3), np.uint8)] * 45), FAST,
                     "too dark"),
        "too_short": (video(tmp_path, "short", handless(12)), FAST, "too short (0.4 s"),
        "not_video": (b"%PDF-1.4 not a video at all\n" * 100, FAST, "not a video"),
        "wrong_hand": ((sample / "video.mp4").read_bytes(), FAST | {"side": "left"},
                       "shows the right hand, but the clinic asked for the left hand"),
    }

    async def body(server, b):
        add_clinician(server, "ada")
        assert await b.sign_in("ada") == 200
        vid = new_visit(server)
        uploads = {code: upload(server, vid, data) for code, (data, _, _) in cases.items()}
        for code, rid in uploads.items():
            await server.video_uploaded(rid, cases[code][1])
        for job in [j for j in jobs_of(server, vid)]:
            await ended(server, job)
        status, visit = await b.call("GET", f"/api/visits/{vid}")
        by_video = {j["recording"]: j for j in visit["jobs"]}
        for code, rid in uploads.items():
            shown = by_video[rid]
            assert (shown["state"], shown["reason"]) == ("failed", code), shown
            assert cases[code][2] in shown["error"] and "/" not in shown["error"], shown["error"]
        # Every upload is kept, byte for byte; no session was stored; the patient may send again.
        kept = {r["id"]: r for r in visit["recordings"]}
        assert set(uploads.values()) <= set(kept) and not [r for r in kept.values() if r["source"] == "job"]
        status, data = await b.call("GET", f"/api/recordings/{uploads['not_video']}")
        assert data == cases["not_video"][0]
        assert visit["visit"]["state"] == "waiting"
        failed = [d["reason"] for _, action, d in audited(server, vid) if action == "job_failed"]
        assert sorted(failed) == sorted(cases)
        with pytest.raises(VrmiError, match="unknown colour"):
            await server.video_uploaded(uploads["no_hand"], {"colour": "blue"})
        with pytest.raises(VrmiError, match="not a video to process"):
            with server.clinic.db.session() as s:
                r = visits.add_recording(s, s.get(schema.Visit, vid), "model", "upload", new_key(),
                                         "0" * 64, 1, actor="device:1")
            await server.video_uploaded(r.id)

    serve(tmp_path, database_url, body)


def jobs_of(server: ClinicServer, visit_id: str) -> list[str]:
    with server.clinic.db.session() as s:
        return [j["id"] for j in jobs.jobs_json(s, visit_id)]


def test_a_restart_runs_again_what_was_processing_and_stores_one_result(tmp_path, database_url, sample):
    data = (sample / "video.mp4").read_bytes()
    state = {}

    async def first(server, b):  # stopped mid-job: its pool process is killed with it
        state["visit"] = vid = new_visit(server)
        state["video"] = rid = upload(server, vid, data)
        state["job"] = job_id = (await server.video_uploaded(rid, FAST))["id"]
        await until(lambda: True if job_row(server, job_id).progress > 0 else None, 60, "progress")

    async def second(server, b):
        job = job_row(server, state["job"])
        assert job.state in ("queued", "processing")  # requeued at the start, maybe running
        job = await ended(server, state["job"])
        assert job.state == "ready" and job.attempts == 2, (job.state, job.error)
        actions = [a for _, a, _ in audited(server, state["visit"])]
        assert actions.count("job_started") == 2 and "job_requeued" in actions
        # Running it again (a second server that picked it up, a retry) replaces nothing.
        with server.clinic.db.session() as s:
            assert jobs.finish(s, job.id, {"session": (new_key(), "0" * 64, 1)}, None, 2.0,
                               "local") is None
        retry = await server.video_uploaded(state["video"], FAST)
        assert retry["id"] != job.id
        again = await ended(server, retry["id"])
        assert again.state == "ready" and again.result_id == job.result_id
        with server.clinic.db.session() as s:
            made = s.execute(sa.select(schema.Recording.id, schema.Recording.kind)
                             .where(schema.Recording.source == "job")).all()
        assert [i for i, kind in made if kind == "session"] == [job.result_id]
        assert sorted(kind for _, kind in made) == ["keyframes", "model", "recording", "session"]  # once each

    serve(tmp_path, database_url, first)
    assert job_row_after(tmp_path, database_url, state["job"]) == "processing"
    serve(tmp_path, database_url, second)


def job_row_after(tmp_path, database_url, job_id) -> str:
    from vrmi.clinic.database import Database

    db = Database(database_url)
    try:
        with db.session() as s:
            return s.get(schema.Job, job_id).state
    finally:
        db.dispose()


def test_a_scheduler_address_that_would_send_videos_in_the_clear_is_refused():
    assert check_scheduler("tcp://127.0.0.1:8786", None)
    for bad, why in (("tcp://10.0.0.5:8786", "unencrypted"), ("tls://sched:8786", "needs the CA"),
                     ("ucx://sched:8786", "expected tls://"), ("sched", "expected tls://")):
        with pytest.raises(VrmiError, match=why):
            check_scheduler(bad, None)


def test_commands_refuse_a_cluster_they_cannot_use_safely(tmp_path, capsys):
    from vrmi.cli import main

    for argv, why in ((["worker", "--scheduler", "tcp://10.0.0.5:8786"], "unencrypted"),
                      (["worker", "--scheduler", "tls://sched:8786", "--dask-ca", "ca.pem"],
                       "go together"),
                      (["worker", "--scheduler", "tls://sched:8786", "--dask-ca", "ca.pem",
                        "--dask-cert", "c.pem", "--dask-key", "k.pem"], "no such file"),
                      (["serve", "--data", str(tmp_path), "--scheduler", "tls://sched:8786"],
                       "needs the CA"),
                      (["serve", "--data", str(tmp_path), "--job-workers", "0"], "more than 0")):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"vrmi {argv[0]}: error: ") and why in err and "\n" not in err, err


def test_jobs_on_a_dask_cluster_survive_a_killed_worker(tmp_path, postgres_cluster, sample):
    """Two jobs, one on each worker (the scheduler's own view of where each runs); the second
    one's worker SIGKILLed mid-job; the scheduler gives its task to the other, which ends it.
    On PostgreSQL only: a clinic that outgrows one machine has outgrown SQLite too (and the
    rows' updates are those of the local pool's tests, on both)."""
    facts = distributed_run(tmp_path, postgres_cluster.new_database(),
                            (sample / "video.mp4").read_bytes(), loops=2)
    assert facts["workers_used"] == ["w1", "w2"]
    assert 0 < facts["killed_at_progress"] < 0.99
    first, second = facts["jobs"]
    assert first["state"] == "ready" and first["attempts"] == 1
    assert second["state"] == "ready", second["error"]
    # The row shows the move: the worker that finished it, and its second run.
    assert second["worker"] == facts["survivor"] != facts["killed"] and second["attempts"] == 2
    assert [(m["from"], m["to"]) for m in facts["moved"]] == [(facts["killed"], facts["survivor"])]
    assert facts["results"] == 2
    assert facts["distributed_jobs_done"] == 2 and facts["distributed_worker_killed_job_ok"]
