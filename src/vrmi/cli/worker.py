"""vrmi worker: a Dask worker that runs the clinic's processing jobs (uploaded videos into
sessions) for a `vrmi serve --scheduler ADDR` on the same cluster."""

from __future__ import annotations

from pathlib import Path

from vrmi.cli.serve import add_dask_tls, dask_tls


def add_parser(sub) -> None:
    p = sub.add_parser("worker", help="run the clinic's processing jobs on this machine (Dask)",
                       description="Join a Dask scheduler and run vrmi's processing jobs: a video's "
                                   "bytes in, its session's bytes out. The worker keeps no database "
                                   "and no object store; a job's video is on its disk only while "
                                   "the job runs. Start the scheduler with `dask scheduler` and the "
                                   "same TLS files.")
    p.add_argument("--scheduler", required=True, metavar="ADDR",
                   help="tls://HOST:PORT of the scheduler (tcp:// on loopback only)")
    p.add_argument("--name", help="this worker's name, as the jobs' rows show it (default: its address)")
    p.add_argument("--jobs", type=int, default=1, help="jobs run at once (default 1)")
    p.add_argument("--work-dir", type=Path,
                   help="where jobs' temporary files go (default: the system's temporary folder)")
    add_dask_tls(p)


def run(args) -> int:
    from vrmi.clinic.pools import run_worker

    run_worker(args.scheduler, dask_tls(args), name=args.name, jobs=args.jobs, work_dir=args.work_dir)
    return 0
