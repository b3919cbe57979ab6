"""`vrmi process` speed: the whole offline job against the video's own length.

    .venv/bin/python bench/process.py [--runs 3] [--seconds 4] [--workers 2 0] [--quality]

Writes out/bench/process.json, and process_realtime_factor into out/bench/pose.json (the
issue's figures: the demo's 4 s as process_realtime_factor, another length as
process_realtime_factor_<seconds>s), keeping that file's other figures. Each run processes
the synthetic sample (the demo's, or one --seconds long) as `make demo` does (intrinsics,
hand length, frames kept, refinement and texture) once per --workers setting, right after
MediaPipe alone over the same decoded frames in the same process: the machine is shared,
so every figure comes with that baseline and the load average, and settings are compared
run by run, back to back. process_realtime_factor is video seconds over wall seconds
(median of runs, the first --workers setting); above 1 the job keeps up with the video.
--quality scores each run's
session against the sample's truth: the stored poses' mesh error in the image (px, as
bench/pose.py's mesh_px_error_est) and the texture's PSNR over the texels seen (dB, after
one exposure gain per channel, as bench/texture.py's), so that a faster job is seen to be
as good. Each run also gives the CPU seconds of its stages (stage_cpu: pose_pass_cpu_s,
refine_cpu_s, texture_cpu_s), the figure that two cores bound whatever the load.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import statistics
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np

os.environ.setdefault("GLOG_minloglevel", "2")

from vrmi.capture import open_source
from vrmi.hand import HandShape, lbs, load_hand_model
from vrmi.pipeline import offline
from vrmi.pipeline.offline import ProcessOptions, ProcessResult, process_recording
from vrmi.pose.detector import HandDetector
from vrmi.recording import open_session
from vrmi.synth import synthesize
from vrmi.texture import quality
from vrmi.texture.formats import CONFIDENCE, TEXTURE, decode

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "out" / "bench"
STAGES = ("pose_seconds", "detect_seconds", "refine_seconds", "texture_seconds", "write_seconds")
SCORES = ("mesh_px_error", "texture_psnr_db")
STAGE_CPU = ("pose_pass_cpu_s", "refine_cpu_s", "texture_cpu_s")  # stage_cpu()


def _cpu_seconds() -> float:
    """This process's CPU time and that of its children waited for (the refining pool's)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


@contextlib.contextmanager
def stage_cpu() -> Iterator[dict]:
    """The job's CPU seconds per stage, filled in as process_recording runs: pose_pass_cpu_s
    (vrmi.pose.track in this process, MediaPipe's threads included), refine_cpu_s (from the
    pose pass's end to the texture's start: the refining processes' whole CPU, their start-up
    during the pose pass included, reaped when their pool closes) and texture_cpu_s
    (fuse_texture, its encoding threads included). offline's own functions are timed where it
    calls them, and put back after."""
    cpu: dict = {}

    def timed(name: str, f: Callable) -> Callable:
        def run(*args, **kwargs):
            cpu[name + "_start"] = _cpu_seconds()
            try:
                return f(*args, **kwargs)
            finally:
                cpu[name + "_end"] = _cpu_seconds()
        return run

    saved = offline.track, offline.fuse_texture
    offline.track, offline.fuse_texture = timed("pose", saved[0]), timed("texture", saved[1])
    try:
        yield cpu
    finally:
        offline.track, offline.fuse_texture = saved
        if "pose_end" in cpu:
            cpu["pose_pass_cpu_s"] = cpu["pose_end"] - cpu["pose_start"]
        if "texture_end" in cpu:
            cpu["refine_cpu_s"] = cpu["texture_start"] - cpu["pose_end"]
            cpu["texture_cpu_s"] = cpu["texture_end"] - cpu["texture_start"]


def mediapipe_seconds(video: Path) -> float:
    """Wall seconds of MediaPipe alone (tracking mode) over the video's decoded frames."""
    images = [f.image for f in open_source(str(video))]
    with HandDetector(video=True) as det:
        start = time.perf_counter()
        for im in images:
            det.detect(im)
        return time.perf_counter() - start


def scores(sample: Path, result: ProcessResult) -> dict:
    """The job's output against the sample's truth: the stored poses' mesh error in the image
    (median over tracked frames of the mean vertex distance, px) and the stored texture's PSNR
    over the texels it saw (dB, exposure matched)."""
    truth = np.load(sample / "truth.npz")
    t = result.track
    K, rest = t.header.intrinsics.K, t.model.rest(t.shape)
    true_model = load_hand_model(json.loads((sample / "truth.json").read_text())["side"])
    true_rest = true_model.rest(HandShape(truth["betas"], float(truth["scale"])))
    errors = [np.linalg.norm(lbs.project(t.model.pose(rest, f.quats, f.translation)[0], K) - lbs.project(
        true_model.pose(true_rest, truth["quats"][f.index], truth["translations"][f.index])[0], K),
        axis=1).mean() for f in t.frames if f.tracked]
    session = open_session(result.output)
    texture = decode(session.blobs(TEXTURE)[-1][2])
    seen = decode(session.blobs(CONFIDENCE)[-1][2]) > 0
    true_texture = cv2.imread(str(sample / "texture.png"))
    matched = quality.exposure_matched(texture, true_texture, seen)
    return {"mesh_px_error": float(np.median(errors)),
            "texture_psnr_db": quality.psnr(matched, true_texture, seen)}


def one_run(sample: Path, workers: int, hand_length_mm: float, session: Path,
            score: bool = False) -> dict:
    """process_recording on the sample as the demo runs it, into session: wall and CPU
    seconds, its report (and its scores when score)."""
    options = ProcessOptions(output=session,
                             intrinsics=str(sample / "intrinsics.json"),
                             hand_length_mm=hand_length_mm, keep_video=True, workers=workers)
    load = os.getloadavg()[0]
    cpu, start = _cpu_seconds(), time.perf_counter()
    with stage_cpu() as stages:
        result = process_recording(str(sample / "video.mp4"), options)
    wall = time.perf_counter() - start
    report = result.report
    return {"workers": workers, "wall_seconds": wall, "cpu_seconds": _cpu_seconds() - cpu,
            "load_before": load, "load_after": os.getloadavg()[0],
            **{k: report[k] for k in STAGES}, **{k: stages[k] for k in STAGE_CPU},
            "frames_refined": report["frames_refined"],
            **(scores(sample, result) if score else {})}


def summary(runs: list[dict], video_seconds: float) -> dict:
    """Medians of one setting's runs."""
    wall = statistics.median(r["wall_seconds"] for r in runs)
    return {"process_realtime_factor": video_seconds / wall, "wall_seconds": wall,
            "cpu_seconds": statistics.median(r["cpu_seconds"] for r in runs),
            **{k: statistics.median(r[k] for r in runs) for k in STAGES + STAGE_CPU + SCORES
               if k in runs[0]}}


def record_in_pose_json(path: Path, factor: float, seconds: float) -> None:
    """The figure in path (out/bench/pose.json) beside bench/pose.py's (which keeps it when it
    rewrites the file): process_realtime_factor for the demo's 4 s, process_realtime_factor_<s>s
    else."""
    figures = json.loads(path.read_text()) if path.exists() else {}
    figures["process_realtime_factor" if seconds == 4 else f"process_realtime_factor_{seconds:g}s"] = factor
    path.write_text(json.dumps(figures, indent=2) + "\n")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=4.0, help="the sample's length (the demo's: 4)")
    ap.add_argument("--workers", type=int, nargs="+", default=[2, 0],
                    help="refining processes; each setting is run in every run, the first reported")
    ap.add_argument("--quality", action="store_true", help="score each run's session against the truth")
    ap.add_argument("-o", "--output", default=str(OUT / "process.json"),
                    help="the figures (the session beside it, .mcap)")
    ap.add_argument("--pose-json", default=str(OUT / "pose.json"),
                    help="where process_realtime_factor is recorded ('': nowhere)")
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
            runs.append(one_run(sample, workers, meta["hand_length_mm"],
                                Path(args.output).with_suffix(".mcap"), args.quality))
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
    if args.pose_json:
        record_in_pose_json(Path(args.pose_json), result["process_realtime_factor"], args.seconds)
    print(f"vrmi process: {result['process_realtime_factor']:.2f}x real time "
          f"({result['wall_seconds']:.1f} s for {video_seconds:g} s of video, {args.workers[0]} "
          f"workers); MediaPipe alone {result['mediapipe_realtime_factor']:.2f}x; stages "
          + ", ".join(f"{k.removesuffix('_seconds')} {result[k]:.1f} s" for k in STAGES)
          + "; CPU s a video second: " + ", ".join(
              f"{k.removesuffix('_cpu_s')} {result[k] / video_seconds:.2f}" for k in STAGE_CPU))
    return 0


if __name__ == "__main__":
    sys.exit(main())
