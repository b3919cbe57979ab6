"""Processing jobs' figures for out/bench/patient_web.json (#15): a video's job time over its
duration in the server's local pool, and jobs on a real Dask cluster with a worker killed.

    .venv/bin/python bench/clinic_jobs.py [--seconds 4] [-o FILE]

processing_seconds_per_video_second: the demo-length sample (`vrmi synth`'s 4 s, 30 fps,
640x480) through a ClinicServer's pool of one process, the whole pipeline (pose, refinement,
texture), from the upload reported to the job ready; "cold" includes the pool process's start
and imports, the figure is the second job, warm. distributed_*: a `dask scheduler` and two
`vrmi worker` processes on loopback over mutual TLS, two jobs (one on each worker), the
worker of the second killed (SIGKILL) mid-job; ok when the other finishes it.
distributed_run and the helpers are also what tests/test_clinic_jobs.py drives.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "tests"))

import cv2  # noqa: E402
import sqlalchemy as sa  # noqa: E402

from services.dask import DaskCluster  # noqa: E402
from vrmi.clinic import accounts, schema, visits  # noqa: E402
from vrmi.clinic.objects import new_key  # noqa: E402
from vrmi.clinic.server import ClinicConfig, ClinicServer  # noqa: E402

FAST = {"texture": False}  # detection and fit only: a few seconds a job
T = TypeVar("T")


def config(folder: Path, database_url: str, **more: Any) -> ClinicConfig:
    return ClinicConfig(data=folder / "data", database=database_url, port=0, quic=False, **more)


def new_visit(server: ClinicServer) -> str:
    """A visit of a new patient of clinician "ada" (made on first use)."""
    with server.clinic.db.session() as s:
        ada = s.scalar(sa.select(schema.Clinician).where(schema.Clinician.username == "ada"))
        if ada is None:
            ada = accounts.add_clinician(s, "ada", "Dr Ada", "correct horse battery staple")
        p = visits.create_patient(s, server.clinic.sealer, ada, reference="MRN-1")
        return visits.create_visit(s, ada, p.id).id


def upload(server: ClinicServer, visit_id: str, data: bytes) -> str:
    """A video as the patient's device uploads it: an object and a recording of kind video."""
    key = new_key()
    info = server.clinic.objects.put(key, data)
    with server.clinic.db.session() as s:
        v = s.get(schema.Visit, visit_id)
        return visits.add_recording(s, v, "video", "upload", key, info.sha256, info.size,
                                    actor="device:1").id


def job_row(server: ClinicServer, job_id: str) -> schema.Job:
    with server.clinic.db.session() as s:
        job = s.get(schema.Job, job_id)
        assert job is not None
        return job


async def until(check: Callable[[], T | None], timeout_s: float, what: str) -> T:
    """Poll check() (in a thread: it may read the database) every 0.1 s until it is not None."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if (value := await asyncio.to_thread(check)) is not None:
            return value
        await asyncio.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


async def ended(server: ClinicServer, job_id: str, timeout_s: float = 90) -> schema.Job:
    def check() -> schema.Job | None:
        job = job_row(server, job_id)
        return job if job.state in ("ready", "failed") else None

    return await until(check, timeout_s, f"job {job_id} to end")


def audited(server: ClinicServer, visit_id: str) -> list[tuple[str, str, dict]]:
    """The visit's audit events: (actor, action, detail), in order."""
    with server.clinic.db.session() as s:
        return [(e.actor, e.action, e.detail) for e in s.scalars(
            sa.select(schema.AuditEvent).where(schema.AuditEvent.visit_id == visit_id)
            .order_by(schema.AuditEvent.seq))]


def reencoded(video: bytes, folder: Path, *, loops: int = 1, every: int = 1) -> bytes:
    """The video played `loops` over (a job long enough to kill a worker in), keeping every
    `every`th frame (the frame rate divided by it), as one MP4."""
    (folder / "once.mp4").write_bytes(video)
    cap = cv2.VideoCapture(str(folder / "once.mp4"))
    frames = []
    while (got := cap.read())[0]:
        frames.append(got[1])
    fps = cap.get(cv2.CAP_PROP_FPS) / every
    cap.release()
    h, w = frames[0].shape[:2]
    out = cv2.VideoWriter(str(folder / "again.mp4"), cv2.VideoWriter.fourcc(*"mp4v"), fps, (w, h))
    for _ in range(loops):
        for f in frames[::every]:
            out.write(f)
    out.release()
    return (folder / "again.mp4").read_bytes()


async def _running_on(client: Any, job_ids: list[str]) -> dict[str, str] | None:
    """{job id: worker name} once the scheduler shows each job running on its own worker."""
    processing = await client.processing()
    names = {a: w["name"] for a, w in (await client.scheduler.identity(n_workers=-1))["workers"].items()}
    where = {job: names[addr] for addr, keys in processing.items() for key in keys
             for job in job_ids if str(key).startswith(f"vrmi-job-{job}-")}
    return where if len(where) == len(job_ids) and len(set(where.values())) == len(job_ids) else None


async def _distributed(folder: Path, database_url: str, video: bytes, cluster: DaskCluster) -> dict:
    from distributed import Client

    client = await Client(cluster.address, security=cluster.tls.security(), asynchronous=True)
    server = ClinicServer(config(folder, database_url, scheduler=cluster.address,
                                 scheduler_tls=cluster.tls))
    try:
        await client.wait_for_workers(2, timeout=150)
        await server.start()
        started = time.perf_counter()
        vid = new_visit(server)
        ids = [(await server.video_uploaded(upload(server, vid, video), FAST))["id"] for _ in range(2)]
        where = None
        while where is None or min(job_row(server, j).progress for j in ids) <= 0:
            where = await _running_on(client, ids)
            await asyncio.sleep(0.1)
        victim = where[ids[1]]
        progress_at_kill = job_row(server, ids[1]).progress
        cluster.kill(victim)
        rows = [await ended(server, j, 150) for j in ids]
        moved = [d for _, action, d in audited(server, vid) if action == "job_moved"]
        survivor = where[ids[0]]
        return {"jobs": [{"state": r.state, "worker": r.worker, "attempts": r.attempts,
                          "error": r.error} for r in rows],
                "workers_used": sorted(where.values()), "killed": victim,
                "killed_at_progress": progress_at_kill, "moved": moved, "survivor": survivor,
                "seconds": time.perf_counter() - started,
                "results": len({r.result_id for r in rows if r.result_id})}
    finally:
        await server.stop()
        await client.close()


def distributed_run(folder: Path, database_url: str, video: bytes, loops: int = 3) -> dict:
    """Two jobs of the video (played `loops` over) on a fresh cluster of two workers, the
    second job's worker killed once both run; what happened, and the bench's figures."""
    cluster = DaskCluster()
    try:
        cluster.add_worker("w1")
        cluster.add_worker("w2")
        longer = reencoded(video, folder, loops=loops)
        facts = asyncio.run(_distributed(folder, database_url, longer, cluster))
    finally:
        cluster.stop()
    second = facts["jobs"][1]
    moves = [(m["from"], m["to"]) for m in facts["moved"]]
    ok = (second["state"] == "ready" and second["worker"] == facts["survivor"]
          and moves == [(facts["killed"], facts["survivor"])])
    return facts | {"distributed_jobs_done": sum(j["state"] == "ready" for j in facts["jobs"]),
                    "distributed_worker_killed_job_ok": ok}


async def _local_seconds(folder: Path, video: bytes, runs: int) -> list[float]:
    server = ClinicServer(config(folder, f"sqlite:///{folder / 'clinic.db'}"))
    await server.start()
    try:
        seconds = []
        for _ in range(runs):
            vid = new_visit(server)
            rid = upload(server, vid, video)
            started = time.perf_counter()
            job = await ended(server, (await server.video_uploaded(rid))["id"], 600)
            assert job.state == "ready", job.error
            seconds.append(time.perf_counter() - started)
        return seconds
    finally:
        await server.stop()


def measure(seconds: float = 4.0) -> dict[str, Any]:
    """The figures for out/bench/patient_web.json."""
    from vrmi.synth import synthesize

    with tempfile.TemporaryDirectory(prefix="vrmi-bench-jobs-") as tmp:
        folder = Path(tmp)
        sample = synthesize(folder / "sample", seconds=seconds, fps=30.0)
        video = (sample / "video.mp4").read_bytes()
        cold, warm = asyncio.run(_local_seconds(folder / "local", video, 2))
        (folder / "dask").mkdir()
        dist = distributed_run(folder / "dask", f"sqlite:///{folder / 'dask.db'}", video, loops=1)
    return {"processing_seconds_per_video_second": round(warm / seconds, 2),
            "processing_seconds_per_video_second_cold": round(cold / seconds, 2),
            "processing_video_seconds": seconds,
            "distributed_jobs_done": dist["distributed_jobs_done"],
            "distributed_worker_killed_job_ok": dist["distributed_worker_killed_job_ok"],
            "distributed_seconds": round(dist["seconds"], 1),
            "measured_on": "this machine's CPU (2 cores shared), pool of 1 process; jobs on "
                           "the cluster with the texture off"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=4.0, help="the sample's length (demo: 4)")
    parser.add_argument("-o", "--output", type=Path, help="also write the figures here")
    args = parser.parse_args()
    text = json.dumps(measure(args.seconds), indent=2)
    print(text)
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(text + "\n")


if __name__ == "__main__":
    main()
