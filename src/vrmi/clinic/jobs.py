"""Processing jobs: an uploaded video becomes a session recording of its visit (#15).

A job is a row of `schema.Job`: queued, processing (with its progress, 0-1), ready (its
result a recording of kind "recording", source "job", whose parent is the video) or failed
(its reason, a code and a sentence in plain words for the patient and the clinician; the
video is kept). The row functions take the caller's Session; `JobRunner` runs the jobs of
one `vrmi serve`, in a local process pool or on a Dask cluster (`pools.py`), on the work of
`jobwork.py`. Every change is audited, actor "system" (the queueing: its caller's actor).

Nothing is lost to a restart: a job left processing goes back to queued at the next start
and runs again; a run never replaces a result, and stores a new recording only if no run of
that video stored one. The video, opened for the run, is a file in the clear only in a 0700
folder under DATA/jobs/, removed after the run and, after a kill, at the next start.
"""

from __future__ import annotations

import asyncio
import logging
import shutil
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from vrmi.clinic import audit, jobwork, visits
from vrmi.clinic.access import Refusal, changed
from vrmi.clinic.objects import new_key
from vrmi.clinic.pools import RunCrashed, RunLost
from vrmi.clinic.schema import Job, Recording, Visit, utcnow
from vrmi.clinic.vault import TamperedError
from vrmi.errors import VrmiError
from vrmi.streaming.log import event

SYSTEM = "system"
MAX_ATTEMPTS = 3  # runs started; a job whose runs keep dying fails ("crashed") after these
ACTIVE = ("queued", "processing")
_FLUSH_S = 0.5  # progress is written to the database at most this often
STOP_S = 10.0  # how long a stop waits for the runs it cancelled
_POLL_S = 5.0  # queued jobs looked for this often besides when woken (another server's)


def _iso(at) -> str | None:
    return None if at is None else at.isoformat()


def _where(s: Session, job: Job) -> tuple[Recording, Visit]:
    video = s.get(Recording, job.recording_id)
    assert video is not None  # the job's row goes with its recording (ON DELETE CASCADE)
    visit = s.get(Visit, video.visit_id)
    assert visit is not None
    return video, visit


def _audit(s: Session, job: Job, action: str, outcome: str = "ok", actor: str = SYSTEM,
           **detail: Any) -> None:
    video, visit = _where(s, job)
    audit.record(s, actor, action, outcome=outcome, patient_id=visit.patient_id,
                 visit_id=visit.id, recording_id=video.id, detail={"job": job.id, **detail})


def enqueue(s: Session, recording_id: str, options: dict[str, Any] | None = None, *,
            actor: str = SYSTEM) -> Job:
    """A job for the visit's uploaded video; the visit goes to processing. The video's job
    still queued or processing if it has one (an upload's end reported twice). options:
    jobwork.JobOptions as a dict (the hand's length, the hand asked for)."""
    video = s.get(Recording, recording_id)
    if video is None:
        raise Refusal(f"recording {recording_id}: no such recording", 404)
    if video.kind != "video":
        raise Refusal(f"recording {recording_id}: a {video.kind}, not a video to process", 400)
    try:
        checked = jobwork.JobOptions.from_dict(options).to_dict()
    except VrmiError as e:
        raise Refusal(str(e), 400) from None
    active = s.scalars(sa.select(Job).where(Job.recording_id == video.id, Job.state.in_(ACTIVE))
                       .order_by(Job.created_at).limit(1)).first()
    if active is not None:
        return active
    visit = s.get(Visit, video.visit_id)
    assert visit is not None
    visits.set_state(s, visit, "processing", actor=actor)
    job = Job(recording_id=video.id, options=checked)
    s.add(job)
    s.flush()
    _audit(s, job, "job_queued", actor=actor)
    return job


def job_json(job: Job) -> dict[str, Any]:
    """A job as the clinician's API and the patient's page show it."""
    return {"id": job.id, "recording": job.recording_id, "state": job.state,
            "progress": round(job.progress, 4), "error": job.error, "reason": job.reason,
            "result": job.result_id, "attempts": job.attempts, "worker": job.worker,
            "created_at": _iso(job.created_at), "updated_at": _iso(job.updated_at)}


def jobs_json(s: Session, visit_id: str) -> list[dict[str, Any]]:
    """The visit's jobs, oldest first (the caller has checked who may see the visit)."""
    rows = s.scalars(sa.select(Job).join(Recording, Job.recording_id == Recording.id)
                     .where(Recording.visit_id == visit_id).order_by(Job.created_at, Job.id))
    return [job_json(j) for j in rows]


def recover(s: Session) -> list[str]:
    """At start: the jobs a stopped server left processing go back to queued."""
    left = list(s.scalars(sa.select(Job).where(Job.state == "processing").order_by(Job.created_at)))
    for job in left:
        job.state, job.progress, job.updated_at = "queued", 0.0, utcnow()
        _audit(s, job, "job_requeued", attempts=job.attempts)
    s.flush()
    return [j.id for j in left]


def claim(s: Session, limit: int) -> list[tuple[str, str, dict[str, Any]]]:
    """Up to limit queued jobs, oldest first, now processing: [(job id, video's object key,
    options)]. A job already started MAX_ATTEMPTS times fails instead. Safe with several
    servers on one database: a job goes to the one whose update finds it still queued."""
    ids = list(s.scalars(sa.select(Job.id).where(Job.state == "queued")
                         .order_by(Job.created_at, Job.id).limit(limit)))
    claimed = []
    for job_id in ids:
        now = utcnow()
        if not changed(s, sa.update(Job).where(Job.id == job_id, Job.state == "queued")
                       .values(state="processing", progress=0.0, updated_at=now,
                               attempts=Job.attempts + 1, worker=None)):
            continue
        job = s.get(Job, job_id, populate_existing=True)
        assert job is not None
        if job.attempts > MAX_ATTEMPTS:
            fail(s, job, "crashed", attempts=MAX_ATTEMPTS)
            continue
        _audit(s, job, "job_started", attempt=job.attempts)
        video, _ = _where(s, job)
        claimed.append((job.id, video.object_key, dict(job.options or {})))
    return claimed


def record_progress(s: Session, job_id: str, fraction: float, worker: str) -> None:
    """A running job's progress; a worker other than the one it ran on: the job moved (its
    first worker died and the cluster gave it to another), audited and counted."""
    job = s.get(Job, job_id, with_for_update=True)
    if job is None or job.state != "processing":
        return
    if job.worker is not None and job.worker != worker:
        job.attempts += 1
        _audit(s, job, "job_moved", **{"from": job.worker, "to": worker})
        job.progress = 0.0
    job.worker = worker
    job.progress = max(job.progress, min(1.0, max(0.0, fraction)))
    job.updated_at = utcnow()


def _settle_visit(s: Session, visit: Visit) -> None:
    """A job ended: a visit processing with no job left to run is ready if it holds a
    session (a job's, or one the patient sent), else waiting for the patient to send again."""
    if visit.state != "processing":
        return
    active = sa.select(Job.id).join(Recording, Job.recording_id == Recording.id).where(
        Recording.visit_id == visit.id, Job.state.in_(ACTIVE)).limit(1)
    if s.scalar(active) is not None:
        return
    visits.set_state(s, visit, "ready" if visits.has_session(s, visit) else "waiting", actor=SYSTEM)


def fail(s: Session, job: Job, code: str, error: str | None = None, **values: Any) -> None:
    """The job failed for reason code (jobwork.REASONS); error: the sentence, if already made."""
    job.state, job.reason, job.updated_at = "failed", code, utcnow()
    job.error = error or jobwork.reason_text(code, **values)
    _audit(s, job, "job_failed", outcome="failed", reason=code, attempt=job.attempts)
    _settle_visit(s, _where(s, job)[1])


def requeue(s: Session, job_id: str, why: str) -> None:
    """A run lost through no fault of the video: the job waits to run again."""
    job = s.get(Job, job_id, with_for_update=True)
    if job is None or job.state != "processing":
        return
    job.state, job.progress, job.updated_at = "queued", 0.0, utcnow()
    _audit(s, job, "job_requeued", attempts=job.attempts, why=why)


def finish(s: Session, job_id: str, stored: dict[str, tuple[str, str, int]], stream: Any,
           duration_s: float, worker: str) -> str | None:
    """A run's results stored as objects: stored["session"] the session file, the others the
    page's blobs made of it, each (object key, sha256, size). The job is ready, its results new
    recordings of the visit (parent: the video) unless a run of this video stored them already.
    -> the visit's id when they are new (the caller tells its room), None (the caller deletes
    the objects: nothing is replaced)."""
    job = s.get(Job, job_id, with_for_update=True)
    if job is None:
        return None
    video, visit = _where(s, job)
    if visit.state == "closed":
        if job.state == "processing":
            fail(s, job, "visit_closed")
        return None
    result = job.result_id or s.scalar(sa.select(Recording.id).where(
        Recording.parent_id == video.id, Recording.source == "job", Recording.kind == "session")
        .order_by(Recording.created_at).limit(1))
    new = result is None
    if new:
        for kind, (key, sha256, size) in stored.items():
            r = visits.add_recording(s, visit, kind, "job", key, sha256, size, duration_s,
                                     parent_id=video.id, actor=SYSTEM)
            result = r.id if kind == "session" else result
        visit.stream = stream  # the joints the blobs are bound with, for a room reopened later
    if job.state != "ready":
        job.state, job.progress, job.result_id = "ready", 1.0, result
        job.error = job.reason = None
        job.worker, job.updated_at = worker, utcnow()
        _audit(s, job, "job_finished", result=result, worker=worker, new=new)
        _settle_visit(s, visit)
    return visit.id if new else None


class JobRunner:
    """The jobs of one server, run on a pool as its slots free up. pool_factory(progress):
    the pool (pools.make_pool), which reports each job's progress to `progress`; that is
    written to the database in batches. on_result: called on the event loop with a finished
    job's page blobs."""

    def __init__(self, clinic, pool_factory, on_result=lambda visit_id, blobs, stream: None) -> None:
        self.clinic = clinic
        self.on_result = on_result  # (visit id, {name: bytes}, stream): tell its room, if open
        self.pool = pool_factory(self.progress)
        self.folder = clinic.config.data / "jobs"
        self._pending: dict[str, tuple[float, str]] = {}
        self._lock = threading.Lock()
        self._wake = asyncio.Event()
        self._running: set[asyncio.Task] = set()
        self._loop_task: asyncio.Task | None = None

    async def start(self) -> None:
        self.folder.mkdir(mode=0o700, exist_ok=True)
        await asyncio.to_thread(jobwork.sweep, self.folder)  # videos a killed run left
        await self.pool.start()
        with self.clinic.db.session() as s:
            back = recover(s)
        if back:
            event("jobs_requeued", jobs=len(back))
        self._loop_task = asyncio.create_task(self._loop())

    async def stop(self) -> None:
        tasks = [t for t in (self._loop_task, *self._running) if t is not None]
        for t in tasks:
            t.cancel()
        # Bounded: a run waiting on a pool process that will never answer must not keep the
        # server from stopping (seen twice in the test suite); the pool's stop ends them all.
        if tasks:
            _, stuck = await asyncio.wait(tasks, timeout=STOP_S)
            if stuck:
                event("jobs_not_stopped", logging.WARNING, tasks=len(stuck))
        await self.pool.stop()
        await asyncio.to_thread(self._flush)

    def wake(self) -> None:
        """A job was queued: look for work now rather than at the next tick."""
        self._wake.set()

    def progress(self, job_id: str, fraction: float, worker: str) -> None:
        """From any thread: the newest progress of a running job, written at the next flush."""
        with self._lock:
            self._pending[job_id] = (fraction, worker)

    def _flush(self) -> None:
        with self._lock:
            pending, self._pending = self._pending, {}
        if pending:
            with self.clinic.db.session() as s:
                for job_id, (fraction, worker) in pending.items():
                    record_progress(s, job_id, fraction, worker)

    async def _loop(self) -> None:
        looked = -_POLL_S
        while True:
            free = self.pool.capacity - len(self._running)
            if free <= 0:
                self._wake.clear()  # nothing to claim into; a run that ends sets it again
            elif self._wake.is_set() or time.monotonic() - looked >= _POLL_S:
                self._wake.clear()
                looked = time.monotonic()
                for job_id, key, options in await asyncio.to_thread(self._claim, free):
                    task = asyncio.create_task(self._run(job_id, key, options))
                    self._running.add(task)
                    task.add_done_callback(self._ended)
            if self._pending:
                await asyncio.to_thread(self._flush)
            try:
                await asyncio.wait_for(self._wake.wait(), _FLUSH_S)
            except TimeoutError:
                pass

    def _ended(self, task: asyncio.Task) -> None:
        self._running.discard(task)
        self._wake.set()

    def _claim(self, limit: int) -> list[tuple[str, str, dict[str, Any]]]:
        with self.clinic.db.session() as s:
            return claim(s, limit)

    async def _run(self, job_id: str, key: str, options: dict[str, Any]) -> None:
        workdir = Path(tempfile.mkdtemp(prefix="vrmi-job-", dir=self.folder))  # 0700
        started = time.perf_counter()
        try:
            video = workdir / jobwork.VIDEO
            await asyncio.to_thread(self._open_video, key, video)
            outcome = await self.pool.run(job_id, video, workdir, options)
            await asyncio.to_thread(self._flush)  # the last progress before the end
            if outcome.get("ok"):
                visit_id = await asyncio.to_thread(self._store, job_id, outcome)
                if visit_id is not None:
                    self.on_result(visit_id, outcome["blobs"], outcome["stream"])
            else:
                await asyncio.to_thread(self._failed, job_id, outcome["reason"], outcome["error"],
                                        worker=outcome.get("worker"))
            event("job_ended", job=job_id, ok=bool(outcome.get("ok")), reason=outcome.get("reason"),
                  seconds=round(time.perf_counter() - started, 2))
        except TamperedError:
            event("object_tampered", logging.ERROR, object=key)
            await asyncio.to_thread(self._failed, job_id, "damaged", None)
        except RunCrashed:
            await asyncio.to_thread(self._failed, job_id, "crashed", None)
        except RunLost as e:
            event("job_run_lost", logging.WARNING, job=job_id, why=str(e))
            await asyncio.to_thread(self._requeue, job_id, str(e))
        except (OSError, VrmiError, sa.exc.SQLAlchemyError) as e:
            # Storage or the database failed: the video is not at fault; try again later.
            event("job_run_failed", logging.ERROR, job=job_id, error=type(e).__name__)
            await asyncio.to_thread(self._requeue, job_id, type(e).__name__)
        except Exception as e:  # noqa: BLE001 - a bug in the run: it would fail again the same way
            event("job_error", logging.ERROR, job=job_id, error=type(e).__name__)
            await asyncio.to_thread(self._failed, job_id, "failed", None, type(e).__name__)
        finally:
            await asyncio.to_thread(shutil.rmtree, workdir, True)

    def _open_video(self, key: str, path: Path) -> None:
        with open(path, "wb") as f:
            for segment in self.clinic.objects.open(key):
                f.write(segment)

    def _store(self, job_id: str, outcome: dict[str, Any]) -> str | None:
        """The run's session and page blobs kept -> the visit to tell (finish's answer)."""
        stored: dict[str, tuple[str, str, int]] = {}
        try:
            key = new_key()
            with self.clinic.objects.writer(key) as w, open(outcome["session"], "rb") as f:
                while chunk := f.read(1 << 20):
                    w.write(chunk)
                info = w.commit()
            stored["session"] = (key, info.sha256, info.size)
            for name, data in outcome["blobs"].items():
                key = new_key()
                info = self.clinic.objects.put(key, data)
                stored[name] = (key, info.sha256, info.size)
            with self.clinic.db.session() as s:
                visit_id = finish(s, job_id, stored, outcome["stream"], outcome["duration_s"],
                                  outcome["worker"])
        except BaseException:
            self._forget(stored)
            raise
        if visit_id is None:
            self._forget(stored)
        return visit_id

    def _forget(self, stored: dict[str, tuple[str, str, int]]) -> None:
        for key, _, _ in stored.values():
            self.clinic.objects.delete(key)

    def _failed(self, job_id: str, code: str, error: str | None, cause: str = "",
                worker: str | None = None) -> None:
        with self.clinic.db.session() as s:
            job = s.get(Job, job_id, with_for_update=True)
            if job is not None and job.state == "processing":
                job.worker = worker or job.worker
                fail(s, job, code, error, attempts=job.attempts, cause=cause)

    def _requeue(self, job_id: str, why: str) -> None:
        with self.clinic.db.session() as s:
            requeue(s, job_id, why)
