"""RGB-D reconstruction benchmark: speed, size and accuracy of every path.

    .venv/bin/python bench/rgbd.py [--quick]

Real frames: every 640x480 frame in ../shared/testdata/rgbd (Open3D/Redwood room,
PCL Kinect desk, SR305 real hand). Synthetic: the hand model in five poses,
ray-cast exactly (and once more with 1 mm depth noise). Times are medians over
runs per frame; accuracy medians over poses. Writes out/bench/rgbd.json.
The original system: 1.8 s and 2.6 MB per frame.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from vrmi.reconstruct import (  # noqa: E402
    ReconstructParams,
    load_intrinsics,
    open_recording,
    reconstruct,
    reconstruct_frame,
    reconstruct_views,
)
from vrmi.reconstruct.accuracy import evaluate, visible_samples  # noqa: E402
from vrmi.reconstruct.synthetic import look_at, posed_hand, render_depth  # noqa: E402
from vrmi.records import Intrinsics  # noqa: E402

ORIGINAL_S, ORIGINAL_BYTES = 1.8, 2.6e6
RGBD = ROOT.parent / "shared" / "testdata" / "rgbd"
PATHS = ("realtime", "poisson", "ball-pivoting")


def real_sequences() -> dict[str, object]:
    sr305 = Intrinsics(476.007, 476.007, 313.683, 242.755, 640, 480)
    return {
        "open3d_redwood": open_recording(
            RGBD / "open3d_testdata" / "RGBD",
            intrinsics=load_intrinsics(RGBD / "open3d_testdata" / "camera_primesense.json")),
        "pcl_kinect": open_recording(RGBD / "pcl_grabber_sequences"),
        "sr305_hand_230536": open_recording(RGBD / "sr305_hand_depth_ondris" / "20210326-230536",
                                            intrinsics=sr305, unit="sr305"),
        "sr305_hand_231615": open_recording(RGBD / "sr305_hand_depth_ondris" / "20210326-231615",
                                            intrinsics=sr305, unit="sr305"),
    }


def timed(frame, method: str, runs: int):
    params = ReconstructParams(method=method)
    results = [reconstruct_frame(frame, params) for _ in range(runs)]
    return float(np.median([r.seconds for r in results])), len(results[0].data), results[0]


def noisy(frame, sigma_m: float, seed: int):
    """Depth plus Gaussian noise growing with z^2 (structured light / stereo), 0.1 mm steps."""
    from vrmi.reconstruct.rgbd import make_frame

    rng = np.random.default_rng(seed)
    z = frame.depth
    zn = np.where(z > 0, z + rng.normal(0, 1, z.shape) * sigma_m * (z / 0.4) ** 2, 0)
    zn = np.round(zn / 1e-4) * 1e-4
    return make_frame(frame.index, frame.time_s, zn.astype(np.float32), 1.0, frame.intrinsics, frame.color,
                      frame.name + " +noise")


def real_frames(out: dict, rt_runs: int, slow_runs: int) -> None:
    """Speed and size of each path on the shared real RGB-D sets, into out."""
    per_path: dict[str, dict[str, list[float]]] = {p: {"s": [], "bytes": []} for p in PATHS}
    datasets = {}
    if RGBD.is_dir():
        for name, seq in real_sequences().items():
            frames = list(seq)
            row = {"frames": len(frames)}
            for method in PATHS:
                # The slow paths on at most 3 frames per set keep the whole run within minutes.
                chosen = frames if method == "realtime" else frames[:: max(1, len(frames) // 3)][:3]
                runs = rt_runs if method == "realtime" else slow_runs
                s, b, v = [], [], []
                for f in chosen:
                    sec, nbytes, r = timed(f, method, runs)
                    s.append(sec)
                    b.append(nbytes)
                    v.append(r.mesh.num_vertices)
                per_path[method]["s"] += s
                per_path[method]["bytes"] += b
                row[method] = {"s_per_frame": float(np.median(s)), "bytes_per_frame": float(np.median(b)),
                               "vertices": float(np.median(v)), "frames_timed": len(chosen)}
                print(f"{name:20s} {method:14s} {np.median(s) * 1000:8.1f} ms/frame  "
                      f"{np.median(b) / 1000:7.1f} KB/frame  {np.median(v):7.0f} vertices", flush=True)
            datasets[name] = row
        # Session bytes per frame (Draco + the session's base64/JSON framing, zstd chunks).
        with tempfile.TemporaryDirectory() as tmp:
            seq = real_sequences()["sr305_hand_230536"]
            rep = reconstruct(seq, Path(tmp) / "s.vrmi")
            out["realtime_session_bytes_per_frame_sr305"] = (Path(tmp) / "s.vrmi").stat().st_size / rep.meshed
    else:
        print(f"no real frames: {RGBD} not found", flush=True)
    out["datasets"] = datasets
    for method, key in zip(PATHS, ("realtime", "poisson", "ball_pivoting")):
        if per_path[method]["s"]:
            s = float(np.median(per_path[method]["s"]))
            b = float(np.median(per_path[method]["bytes"]))
            out[f"{key}_s_per_frame"] = s
            out[f"{key}_bytes_per_frame"] = b
            out[f"{key}_speedup_vs_original"] = ORIGINAL_S / s
            out[f"{key}_size_ratio_vs_original"] = b / ORIGINAL_BYTES
    if "realtime_s_per_frame" in out:
        out["realtime_fps"] = 1.0 / out["realtime_s_per_frame"]
        # The median frame is a hand; the scene sets (whole rooms in view) are the slowest and largest.
        out["realtime_fps_worst_dataset"] = min(1.0 / d["realtime"]["s_per_frame"] for d in datasets.values())
        out["realtime_bytes_per_frame_worst_dataset"] = max(d["realtime"]["bytes_per_frame"]
                                                            for d in datasets.values())


def synthetic_accuracy(poses: int, rt_runs: int) -> tuple[dict[str, dict[str, list[float]]], list[float]]:
    """Each path's accuracy on rendered hands (exact and with 1 mm noise): the figures per
    path and frame kind, and the realtime path's seconds per exact frame."""
    acc: dict[str, dict[str, list[float]]] = {}
    syn_rt_s = []
    for k in range(poses):
        hand = posed_hand(curl=0.15 * k, seed=k)
        view = render_depth(hand, index=k)
        vis = visible_samples(hand, [view.camera_from_world], n=60_000, seed=k)
        for label, frame in (("exact", view.frame), ("noise1mm", noisy(view.frame, 0.001, k))):
            for method in PATHS:
                sec, nbytes, r = timed(frame, method, rt_runs if method == "realtime" else 1)
                if method == "realtime" and label == "exact":
                    syn_rt_s.append(sec)
                a = evaluate(r.mesh, hand, vis, n=60_000, seed=k)
                d = acc.setdefault(f"{method}/{label}", {"chamfer_mm": [], "f2": [], "f5": [], "bytes": []})
                d["chamfer_mm"].append(a.chamfer_m * 1000)
                d["f2"].append(a.fscore[0.002])
                d["f5"].append(a.fscore[0.005])
                d["bytes"].append(nbytes)
    return acc, syn_rt_s


def merged_views() -> dict:
    """Five views of one synthetic hand merged by ICP, then Poisson: accuracy, time, size."""
    # Palm to back: five views 45 degrees apart merged by ICP from 4 deg / 4 mm guesses, then Poisson.
    hand = posed_hand(curl=0.3)
    c = hand.vertices.mean(0).astype(float)
    cams = [look_at(c + 0.4 * np.array([np.sin(np.radians(a)), 0, -np.cos(np.radians(a))]), c)
            for a in (0, 45, 90, 135, 180)]
    frames = [render_depth(hand, T, index=i).frame for i, T in enumerate(cams)]
    rng = np.random.default_rng(0)
    inits = [None]
    from scipy.spatial.transform import Rotation

    c0 = cams[0][:3, :3] @ c + cams[0][:3, 3]
    for T in cams[1:]:
        ax = rng.normal(size=3)
        R = Rotation.from_rotvec(ax / np.linalg.norm(ax) * np.radians(4)).as_matrix()
        P = np.eye(4)
        sh = rng.normal(size=3)
        P[:3, :3], P[:3, 3] = R, c0 - R @ c0 + sh / np.linalg.norm(sh) * 0.004
        inits.append(P @ cams[0] @ np.linalg.inv(T))
    r = reconstruct_views(frames, inits, ReconstructParams(method="poisson"))
    W = np.linalg.inv(cams[0])
    from vrmi.reconstruct.geometry import Mesh

    merged = Mesh((r.mesh.vertices @ W[:3, :3].T + W[:3, 3]).astype(np.float32), r.mesh.faces)
    a = evaluate(merged, hand, visible_samples(hand, cams, n=60_000), n=60_000)
    return {"chamfer_mm": a.chamfer_m * 1000, "fscore_2mm": a.fscore[0.002],
            "fscore_5mm": a.fscore[0.005], "seconds": r.seconds, "bytes": len(r.data)}


def synthetic_figures(out: dict, acc: dict[str, dict[str, list[float]]], syn_rt_s: list[float]) -> None:
    """The synthetic figures' medians into out; the realtime ones stand in when no real set ran."""
    out["synthetic"] = {k: {m: float(np.median(v)) for m, v in d.items()} for k, d in acc.items()}
    rt = out["synthetic"]["realtime/exact"]
    out["chamfer_mm_synthetic"] = rt["chamfer_mm"]
    out["fscore_2mm_synthetic"] = rt["f2"]
    out["fscore_5mm_synthetic"] = rt["f5"]
    out["realtime_fps_synthetic"] = 1.0 / float(np.median(syn_rt_s))
    if "realtime_fps" not in out:  # no shared data: fall back to the synthetic frames
        out["realtime_fps"] = out["realtime_fps_synthetic"]
        out["realtime_bytes_per_frame"] = rt["bytes"]


def print_figures(out: dict) -> None:
    """The figures a reader compares, one per line."""
    print()
    for k, d in out["synthetic"].items():
        print(f"synthetic {k:24s} chamfer {d['chamfer_mm']:.3f} mm  F@2mm {d['f2']:.3f}  "
              f"F@5mm {d['f5']:.3f}  {d['bytes'] / 1000:.1f} KB")
    m = out["merged_5views_poisson"]
    print(f"synthetic 5 views merged, Poisson: chamfer {m['chamfer_mm']:.3f} mm  "
          f"F@2mm {m['fscore_2mm']:.3f}  F@5mm {m['fscore_5mm']:.3f}  {m['seconds']:.2f} s")
    print()
    for key in ("realtime_fps", "realtime_bytes_per_frame", "realtime_fps_worst_dataset",
                "realtime_bytes_per_frame_worst_dataset", "realtime_session_bytes_per_frame_sr305",
                "poisson_s_per_frame", "ball_pivoting_s_per_frame",
                "chamfer_mm_synthetic", "fscore_2mm_synthetic", "fscore_5mm_synthetic",
                "realtime_speedup_vs_original", "realtime_size_ratio_vs_original",
                "poisson_speedup_vs_original", "ball_pivoting_speedup_vs_original"):
        if key in out:
            print(f"{key:36s} {out[key]:.4g}")
    print(f"(original system: {ORIGINAL_S} s and {ORIGINAL_BYTES / 1e6} MB per frame; bench took "
          f"{out['bench_seconds']:.0f} s)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer runs and poses (smoke test)")
    ap.add_argument("--out", default=str(ROOT / "out" / "bench" / "rgbd.json"))
    args = ap.parse_args()
    rt_runs, slow_runs, poses = (2, 1, 2) if args.quick else (7, 3, 5)
    t_start = time.perf_counter()
    out: dict = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs",
                 "original_s_per_frame": ORIGINAL_S, "original_bytes_per_frame": ORIGINAL_BYTES}

    real_frames(out, rt_runs, slow_runs)
    acc, syn_rt_s = synthetic_accuracy(poses, rt_runs)
    out["merged_5views_poisson"] = merged_views()
    synthetic_figures(out, acc, syn_rt_s)
    out["targets"] = {"realtime_fps_min": 10, "realtime_bytes_per_frame_max": 150_000, "chamfer_mm_max": 3.0}
    out["bench_seconds"] = time.perf_counter() - t_start

    print_figures(out)
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(out, indent=2))
    tmp.replace(path)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
