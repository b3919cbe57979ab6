"""`vrmi process` speed: the whole offline job against the video's own length.

    .venv/bin/python bench/process.py [--runs 3] [--seconds 4] [--workers 2 0]

Writes out/bench/process.json. Each run processes the synthetic sample (the demo's, or
one --seconds long) as `make demo` does (intrinsics, hand length, frames kept, refinement
and texture) once per --workers setting, right after MediaPipe alone over the same decoded
frames in the same process: the machine is shared, so every figure comes with that
baseline and the load average, and settings are compared run by run, back to back.
process_realtime_factor is video seconds over wall seconds (median of runs, the first
--workers setting); above 1 the job keeps up with the video.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("GLOG_minloglevel", "2")

from vrmi.capture import open_source
from vrmi.pipeline.offline import ProcessOptions, process_recording
from vrmi.pose.detector import HandDetector
from vrmi.synth import synthesize

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "out" / "bench"
STAGES = ("pose_seconds", "detect_seconds", "refine_seconds", "texture_seconds", "write_seconds")


def _cpu_seconds() -> float:
    """This process's CPU time and that of its children waited for (the refining pool's)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def mediapipe_seconds(video: Path) -> float:
    """Wall seconds of MediaPipe alone (tracking mode) over the video's decoded frames."""
    images = [f.image for f in open_source(str(video))]
    with HandDetector(video=True) as det:
        start = time.perf_counter()
        for im in images:
            det.detect(im)
        return time.perf_counter() - start


def one_run(sample: Path, workers: int, hand_length_mm: float) -> dict:
    """process_recording on the sample as the demo runs it: wall and CPU seconds, its report."""
    options = ProcessOptions(output=OUT / "process-session.mcap",
                             intrinsics=str(sample / "intrinsics.json"),
                             hand_length_mm=hand_length_mm, keep_video=True, workers=workers)
    load = os.getloadavg()[0]
    cpu, start = _cpu_seconds(), time.perf_counter()
    report = process_recording(str(sample / "video.mp4"), options).report
    wall = time.perf_counter() - start
    return {"workers": workers, "wall_seconds": wall, "cpu_seconds": _cpu_seconds() - cpu,
            "load_before": load, "load_after": os.getloadavg()[0],
            **{k: report[k] for k in STAGES}, "frames_refined": report["frames_refined"]}


def summary(runs: list[dict], video_seconds: float) -> dict:
    """Medians of one setting's runs."""
    wall = statistics.median(r["wall_seconds"] for r in runs)
    return {"process_realtime_factor": video_seconds / wall, "wall_seconds": wall,
            "cpu_seconds": statistics.median(r["cpu_seconds"] for r in runs),
            **{k: statistics.median(r[k] for r in runs) for k in STAGES}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=4.0, help="the sample's length (the demo's: 4)")
    ap.add_argument("--workers", type=int, nargs="+", default=[2, 0],
                    help="refining processes; each setting is run in every run, the first reported")
    ap.add_argument("-o", "--output", default=str(OUT / "process.json"))
    args = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    sample = OUT / f"process-sample-{args.seconds:g}s"
    if not (sample / "truth.json").exists():
        synthesize(sample, seconds=args.seconds)
    meta = json.loads((sample / "truth.json").read_text())
    video_seconds = meta["frames"] / meta["fps"]
    runs: list[dict] = []
    mediapipe = []
    for _ in range(args.runs):
        mediapipe.append(mediapipe_seconds(sample / "video.mp4"))
        for workers in args.workers:
            runs.append(one_run(sample, workers, meta["hand_length_mm"]))
            print(json.dumps({k: round(v, 3) if isinstance(v, float) else v
                              for k, v in runs[-1].items()}), flush=True)
    by_workers = {w: summary([r for r in runs if r["workers"] == w], video_seconds)
                  for w in args.workers}
    mp = statistics.median(mediapipe)
    result = {
        **by_workers[args.workers[0]],
        "video_seconds": video_seconds, "frames": meta["frames"], "cpu_count": os.cpu_count(),
        "workers": args.workers[0],
        "mediapipe_seconds": mp, "mediapipe_realtime_factor": video_seconds / mp,
        # The job's speed as a share of MediaPipe alone's in the same runs: what the load took.
        "process_vs_mediapipe": mp / by_workers[args.workers[0]]["wall_seconds"],
        "by_workers": {str(w): s for w, s in by_workers.items()},
        "runs": runs,
    }
    Path(args.output).write_text(json.dumps(result, indent=2) + "\n")
    print(f"vrmi process: {result['process_realtime_factor']:.2f}x real time "
          f"({result['wall_seconds']:.1f} s for {video_seconds:g} s of video, {args.workers[0]} "
          f"workers); MediaPipe alone {result['mediapipe_realtime_factor']:.2f}x; stages "
          + ", ".join(f"{k.removesuffix('_seconds')} {result[k]:.1f} s" for k in STAGES))
    return 0


if __name__ == "__main__":
    sys.exit(main())
