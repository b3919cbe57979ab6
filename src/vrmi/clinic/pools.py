"""Where processing jobs run: processes of this machine, or a Dask cluster's workers.

Both take a job as (id, the video's file, a private folder, options) and give back
jobwork.process_video's outcome with the session as a file in that folder; progress comes
back as (job id, fraction, worker name) through the sink given at construction, called from
any thread. A run lost through no fault of the video (a pool process killed, the scheduler
gone) raises RunLost, to be run again; one the engine gave up on (its task killed worker
after worker) raises RunCrashed.

Dask (`--scheduler tls://HOST:PORT`): the worker needs neither the database nor the object
store: the video's bytes travel inside the task (so the scheduler can give the task to
another worker when one dies: data scattered to a worker would die with it) and the
session's bytes come back as its result. Anyone who can reach a Dask scheduler can run code
on its workers, so the wire is mutual TLS (DaskTls: every party's certificate signed by the
clinic's CA); plain tcp:// is accepted on loopback only.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import multiprocessing
import secrets
import threading
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from vrmi.clinic import jobwork
from vrmi.errors import VrmiError
from vrmi.pipeline.threads import one_thread_each

ProgressSink = Callable[[str, float, str], None]  # job id, fraction 0-1, worker name
RESOURCE = "vrmi"  # what a vrmi worker offers (one per job it runs at once): jobs go only there
_IN_FLIGHT = 16  # jobs submitted to a cluster at once, their videos in this server's memory


class RunLost(Exception):
    """The run stopped before its end through no fault of the video: run it again."""


class RunCrashed(Exception):
    """The engine gave up on the job: the workers running it died, one after another."""


@dataclass(frozen=True)
class DaskTls:
    """Mutual TLS with the cluster: the CA every party's certificate is signed by, and this
    party's certificate and key (PEM files)."""

    ca: Path
    cert: Path
    key: Path

    def security(self) -> Any:
        from distributed.security import Security

        for what, path in (("CA", self.ca), ("certificate", self.cert), ("key", self.key)):
            if not Path(path).is_file():
                raise VrmiError(f"Dask TLS {what} {path}: no such file")
        return Security(require_encryption=True, tls_ca_file=str(self.ca),
                        tls_client_cert=str(self.cert), tls_client_key=str(self.key),
                        tls_worker_cert=str(self.cert), tls_worker_key=str(self.key))


def check_scheduler(address: str, tls: DaskTls | None) -> str:
    """A scheduler address fit to send videos to: tls:// with certificates, or tcp:// on
    loopback (one machine, nothing crosses a network)."""
    try:
        parts = urlsplit(address)
        host, port = parts.hostname, parts.port
    except ValueError:
        host = port = None
    if not host or not port or parts.scheme not in ("tls", "tcp"):
        raise VrmiError(f"scheduler {address!r}: expected tls://HOST:PORT")
    if parts.scheme == "tls" and tls is None:
        raise VrmiError(f"scheduler {address}: tls:// needs the CA, certificate and key files")
    if parts.scheme == "tcp":
        try:
            loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
        except ValueError:
            loopback = False
        if not loopback:
            raise VrmiError(f"scheduler {address}: videos would cross the network unencrypted; "
                            "use tls:// with certificates (tcp:// only on loopback)")
    return address


def warm() -> None:
    """In a new pool process: the pipeline's modules loaded (the detector's MediaPipe too,
    which pulls in matplotlib), and the per-frame fit's solver compiled (numba compiles it
    at its first call, or loads its cache), by one fit of the model's own pose: a job that
    stalled at the fit's start for minutes on a loaded machine was compiling it."""
    import numpy as np

    from vrmi.hand import lbs, load_hand_model
    from vrmi.pose.fit import make_fitter

    __import__("vrmi.pipeline.offline")
    with contextlib.suppress(ImportError):
        __import__("mediapipe")
    fitter = make_fitter(load_hand_model("right"), np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]))
    params = np.zeros(len(fitter.art.lower))
    params[2], params[3:6] = np.pi, (0.0, 0.05, 0.45)  # the palm to the camera, 45 cm away
    keypoints = fitter.keypoints_camera(params)
    fitter.fit(lbs.project(keypoints, fitter.K), keypoints)


class LocalPool:
    """Jobs in `workers` processes of this machine (processes: the pipeline is CPU-bound and
    holds the GIL), started with the first job, or before it by `warm`.

    A cold process costs a job its spawn, the pipeline's imports (51 s measured at a load of
    17 on 2 cores) and the solver's compilation where its cache is cold (a fresh checkout,
    or one the compiling process was killed before it wrote): the first job waits through
    them, and the job tests' time budget did with it (their "hung" runs, stalled at the fit's
    start). They warm the pool before their clock starts.
    """

    def __init__(self, workers: int, progress: ProgressSink) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= 64:
            raise VrmiError(f"job workers {workers!r}: 1 to 64")
        self.capacity = workers
        self._progress = progress
        # spawn: the server has threads, which a forked child would inherit stopped mid-way.
        self._context = multiprocessing.get_context("spawn")
        self._pool: ProcessPoolExecutor | None = None
        self._queue: Any = None
        self._drain: threading.Thread | None = None
        self._warming: list[asyncio.Future[None]] = []

    async def start(self) -> None:
        pass

    async def warm(self, timeout_s: float) -> bool:
        """Start the pool's processes and load the pipeline in each now; -> whether they were
        ready within timeout_s (the warm-ups go on after it)."""
        pool = self._ensure()
        # One warm-up a process: each submit while none is idle starts one more process.
        with one_thread_each():
            self._warming = [asyncio.wrap_future(pool.submit(warm)) for _ in range(self.capacity)]
        for f in self._warming:  # a warm-up that failed: the job that follows says why
            f.add_done_callback(lambda f: f.cancelled() or f.exception())
        _, pending = await asyncio.wait(self._warming, timeout=timeout_s)
        return not pending

    def _ensure(self) -> ProcessPoolExecutor:
        if self._queue is None:
            self._queue = self._context.Queue()
            self._drain = threading.Thread(target=self._drain_progress, name="vrmi-job-progress",
                                           daemon=True)
            self._drain.start()
        if self._pool is None:
            self._pool = ProcessPoolExecutor(self.capacity, mp_context=self._context,
                                             initializer=jobwork.pool_init, initargs=(self._queue,))
        return self._pool

    def _drain_progress(self) -> None:
        while (item := self._queue.get()) is not None:
            self._progress(*item)

    async def run(self, job_id: str, video: Path, workdir: Path, options: dict[str, Any]) -> dict[str, Any]:
        pool = self._ensure()
        try:
            with one_thread_each():  # a job's process starts at its submit, if none is idle
                future = pool.submit(jobwork.local_job, job_id, str(video), str(workdir), options)
            return await asyncio.wrap_future(future)
        except BrokenProcessPool:
            if self._pool is pool:  # the first of its jobs to see it makes the next pool
                self._pool = None
                pool.shutdown(wait=False, cancel_futures=True)
            raise RunLost("a process of the job pool stopped") from None

    async def stop(self) -> None:
        for f in self._warming:
            f.cancel()
        pool, self._pool = self._pool, None
        if pool is not None:
            # A job may run for minutes: its process is ended, the job stays "processing"
            # and runs again at the next start. (No public way to end them in 3.11.)
            processes = list(getattr(pool, "_processes", {}).values())
            for process in processes:
                process.kill()
            # Not shutdown(wait=True): with its processes killed, the executor's manager thread
            # can wait for ever on results none will send (a stop hung so in the test suite).
            # The killed processes are reaped instead, each within a bound.
            pool.shutdown(wait=False, cancel_futures=True)
            await asyncio.to_thread(lambda: [p.join(5) for p in processes])
        if self._queue is not None:
            self._queue.put(None)
            if self._drain is not None:
                await asyncio.to_thread(self._drain.join, 5)
            self._queue.close()
            self._queue = None


class DaskPool:
    """Jobs on a Dask cluster's vrmi workers (`vrmi worker --scheduler ADDR`)."""

    def __init__(self, address: str, tls: DaskTls | None, progress: ProgressSink,
                 in_flight: int = _IN_FLIGHT) -> None:
        self.address = check_scheduler(address, tls)
        self.capacity = in_flight
        self._security = tls.security() if tls else None
        self._progress = progress
        self._client: Any = None

    async def start(self) -> None:
        from distributed import Client

        try:
            self._client = await Client(self.address, security=self._security, asynchronous=True,
                                        name="vrmi-serve", timeout=20)
        except (OSError, TimeoutError) as e:
            raise VrmiError(f"scheduler {self.address}: cannot reach it ({e})") from None
        self._client.subscribe_topic(jobwork.TOPIC, self._event)

    async def warm(self, timeout_s: float) -> bool:
        return True  # a vrmi worker loads the pipeline before it joins (run_worker)

    def _event(self, event: tuple[float, dict[str, Any]]) -> None:
        msg = event[1]
        if isinstance(msg, dict) and isinstance(msg.get("job"), str):
            self._progress(msg["job"], float(msg.get("progress", 0.0)), str(msg.get("name")))

    async def run(self, job_id: str, video: Path, workdir: Path, options: dict[str, Any]) -> dict[str, Any]:
        import dask
        from distributed import KilledWorker
        from distributed.client import FutureCancelledError
        from distributed.comm.core import CommClosedError

        data = await asyncio.to_thread(video.read_bytes)
        # The video is meant to be in the task (see the module's docstring).
        with dask.config.set({"distributed.admin.large-graph-warning-threshold": "1TiB"}):
            future = self._client.submit(jobwork.remote_job, job_id, data, options, pure=False,
                                         key=f"vrmi-job-{job_id}-{secrets.token_hex(4)}",
                                         resources={RESOURCE: 1})
        del data
        try:
            outcome = await future
        except KilledWorker:
            raise RunCrashed("the workers running it stopped, one after another") from None
        except (FutureCancelledError, CommClosedError, OSError) as e:
            raise RunLost(f"the cluster lost it ({type(e).__name__})") from None
        finally:
            future.release()
        if outcome.get("ok"):
            session = workdir / jobwork.SESSION
            await asyncio.to_thread(session.write_bytes, outcome["session"])
            outcome["session"] = str(session)
        return outcome

    async def stop(self) -> None:
        if self._client is not None:
            await self._client.close()
            self._client = None


def make_pool(scheduler: str | None, tls: DaskTls | None, workers: int,
              progress: ProgressSink) -> LocalPool | DaskPool:
    """The cluster's workers when a scheduler is named, else `workers` local processes."""
    return DaskPool(scheduler, tls, progress) if scheduler else LocalPool(workers, progress)


def run_worker(scheduler: str, tls: DaskTls | None, *, name: str | None, jobs: int,
               work_dir: Path | None) -> None:
    """A Dask worker that runs vrmi jobs, `jobs` at once, until it is stopped."""
    check_scheduler(scheduler, tls)
    if not 1 <= jobs <= 64:
        raise VrmiError(f"--jobs {jobs}: 1 to 64")
    security = tls.security() if tls else None
    from distributed import Worker

    async def main() -> None:
        # The pipeline's modules are loaded before the first job, not during it.
        await asyncio.to_thread(__import__, "vrmi.pipeline.offline")
        async with Worker(scheduler, nthreads=jobs, name=name, security=security,
                          resources={RESOURCE: jobs}, local_directory=str(work_dir) if work_dir else None,
                          dashboard=False) as worker:
            await worker.finished()

    asyncio.run(main())
