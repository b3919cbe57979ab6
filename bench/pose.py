"""Pose pipeline benchmark: speed against MediaPipe alone, accuracy, wire size.

    .venv/bin/python bench/pose.py [--runs 3] [--seconds 4] [--quick] [--real-photos]

Accuracy on two synthetic samples (the demo's, and a second one of another hand, skin, light,
distance and motion: second_sample), each tracked with the offline joint fit over time and
per frame (the live path's causal fit) in the same run: mesh error in the image, jitter
against the truth's, PA-MPJPE, lag; and jitter on a real video against MediaPipe's raw
landmarks.

Writes out/bench/pose.json. Speed is measured on the same in-memory frames in
the same run, alternating MediaPipe alone, the live path (fps_ratio: LiveTracker)
and the offline pose pass (fps_ratio_offline_pose_pass: the joint fit over time
included), and the figure is the ratio of the medians: this machine is shared
and noisy.
Real-photo accuracy uses ../shared/testdata (FreiHAND and OneHand10K samples
with 2D ground truth) when present: the fitted model's 2D keypoints and
MediaPipe's own against the truth, as a fraction of the hand's bounding box.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("GLOG_minloglevel", "2")

import cv2
import numpy as np

from vrmi.capture import FrameSource, default_intrinsics, load_intrinsics, open_source
from vrmi.capture.source import Frame
from vrmi.evaluate import pa_mpjpe
from vrmi.hand import HandShape, lbs, load_hand_model
from vrmi.hand.articulation import build_articulation
from vrmi.pipeline.tracker import LiveTracker
from vrmi.pose import TrackOptions, track
from vrmi.pose.detector import HandDetector
from vrmi.pose.fit import FitWeights, make_fitter
from vrmi.pose.temporal import TemporalWeights
from vrmi.synth import synthesize

ROOT = Path(__file__).resolve().parents[1]
TESTDATA = ROOT.parent / "shared" / "testdata" / "hands"


def _source(images: list[np.ndarray], fps: float) -> FrameSource:
    h, w = images[0].shape[:2]
    return FrameSource("bench", (Frame(i, i / fps, im) for i, im in enumerate(images)), w, h, fps,
                       len(images))


def second_sample(folder: Path, seconds: float) -> Path:
    """The second synthetic sample (#19 item 6), rendered by bench/clinical.py's scene: its
    other hand (shape, 172 mm, skin tone, dimmer light, background; the demo's camera and
    its softness, noise and codec) at 0.6 m (the demo's 0.45 m), in clinical's range-of-motion
    choreography seen from 30 degrees and drifting across the image (the demo: opening,
    closing and turning over). Writes the demo's truth files beside its video."""
    import clinical  # bench/clinical.py: its render and motions, not a copy

    if (folder / "truth.json").exists():
        return folder
    model = load_hand_model("right")
    shape = model.with_length(HandShape(np.random.default_rng(42).normal(0, 1.0, model.num_betas)),
                              clinical.HAND_LENGTH_MM / 1000)
    t = np.arange(int(seconds * clinical.FPS)) / clinical.FPS
    p = clinical.rom_motion(t, yaw_deg=30)
    u = t / t[-1]
    p[:, 3:6] = np.stack([0.05 * np.sin(2 * np.pi * 0.6 * u), 0.05 + 0.02 * np.sin(2 * np.pi * 0.9 * u),
                          0.60 + 0.05 * np.sin(2 * np.pi * 0.5 * u)], axis=1)
    folder.mkdir(parents=True, exist_ok=True)
    clinical.render(folder, p, model, shape, seed=11)
    art = build_articulation(model)
    quats = art.quats(p)
    rest = model.rest(shape)
    kp3d = np.stack([model.pose(rest, q, tr)[1] for q, tr in zip(quats, p[:, 3:6])])
    K = load_intrinsics(folder / "intrinsics.json", 640, 480).K
    np.savez(folder / "truth.npz", times=t, params=p, quats=quats, translations=p[:, 3:6],
             keypoints3d=kp3d, keypoints2d=lbs.project(kp3d, K), betas=shape.betas, scale=shape.scale)
    (folder / "truth.json").write_text(json.dumps(
        {"side": "right", "hand_length_mm": clinical.HAND_LENGTH_MM, "frames": len(t),
         "fps": clinical.FPS, "hand_model": model.name}, indent=2))
    return folder


def _keypoints(model, rest, frames) -> list[np.ndarray | None]:
    return [model.pose(rest, f.quats, f.translation)[1] if f.tracked else None for f in frames]


def jitter(points: list[np.ndarray | None]) -> float:
    """Median over keypoints and frames of |second difference| (the units of points, per
    frame^2), over runs of three frames that all have points."""
    acc = [np.linalg.norm(a - 2 * b + c, axis=-1) for a, b, c in zip(points, points[1:], points[2:])
           if a is not None and b is not None and c is not None]
    return float(np.median(np.concatenate(acc)))


def lag_ms(est: list[np.ndarray | None], truth: np.ndarray, fps: float) -> float:
    """The delay of the estimated keypoints' motion behind the true motion, ms (a causal filter's
    lag; about 0 for none): the time shift, to a tenth of a frame, that best matches their
    frame-to-frame velocities (a steady offset between the two drops out of those)."""
    kp = np.stack([k if k is not None else np.full(truth.shape[1:], np.nan) for k in est])
    v_est, v_true = np.diff(kp, axis=0), np.diff(truth, axis=0)
    frames = np.arange(len(v_true), dtype=float)
    flat = v_true.reshape(len(v_true), -1)

    def error(shift: float) -> float:
        moved = np.stack([np.interp(frames - shift, frames, flat[:, c], np.nan, np.nan)
                          for c in range(flat.shape[1])], axis=1).reshape(v_true.shape)
        return float(np.nanmean(np.linalg.norm(v_est - moved, axis=-1)))

    shifts = np.arange(-3.0, 6.01, 0.1)
    return 1000 * float(shifts[np.argmin([error(s) for s in shifts])]) / fps


def pose_figures(t, sample: Path, refine: bool) -> dict:
    """The poses of a track against the sample's truth: mesh error in the image (px, median
    of per-frame means over the vertices; also after the silhouette refinement of vrmi
    process when refine), keypoint jitter (mm per frame^2) and its ratio to the truth's,
    PA-MPJPE (mm), the causal filter's lag (ms), frames filled by the motion prior."""
    truth = np.load(sample / "truth.npz")
    meta = json.loads((sample / "truth.json").read_text())
    K = t.header.intrinsics.K
    true_model = load_hand_model(meta["side"])
    true_rest = true_model.rest(HandShape(truth["betas"], float(truth["scale"])))
    rest = t.model.rest(t.shape)

    # The true keypoints from the true poses by the model as it is now: the stored ones hold
    # the keypoint offsets (hand/anny_hand.py) of when the sample was rendered.
    true_kp = np.stack([true_model.pose(true_rest, q, tr)[1]
                        for q, tr in zip(truth["quats"], truth["translations"])])

    def mesh_px(frames) -> float:
        errors = [np.linalg.norm(lbs.project(t.model.pose(rest, f.quats, f.translation)[0], K) - lbs.project(
            true_model.pose(true_rest, truth["quats"][f.index], truth["translations"][f.index])[0], K),
            axis=1).mean() for f in frames if f.tracked]
        return float(np.median(errors))

    kp = _keypoints(t.model, rest, t.frames)
    ok = np.array([k is not None for k in kp])
    true_jitter = jitter(list(true_kp))
    out = {"mesh_px_error": mesh_px(t.frames), "jitter_mm": 1000 * jitter(kp),
           "jitter_mm_truth": 1000 * true_jitter, "jitter_ratio_to_truth": jitter(kp) / true_jitter,
           "pa_mpjpe_mm": 1000 * pa_mpjpe(np.stack([k for k in kp if k is not None]),
                                          true_kp[ok]),
           "lag_ms": lag_ms(kp, true_kp, meta["fps"]),
           "frames_filled": sum(f.filled for f in t.frames), "frames_tracked_ratio": float(ok.mean())}
    if refine:
        from vrmi.pipeline.offline import refine_frames

        out["mesh_px_error_refined"] = mesh_px(refine_frames(t, str(sample / "video.mp4"))[0])
    return out


def track_sample(sample: Path, temporal: bool, images: list[np.ndarray] | None = None):
    """vrmi process's pose pass on a sample (its decoded frames when given): with the joint fit
    over time, or per frame with the causal One Euro filter."""
    images = images or [f.image for f in open_source(sample / "video.mp4")]
    meta = json.loads((sample / "truth.json").read_text())
    intr = load_intrinsics(sample / "intrinsics.json", images[0].shape[1], images[0].shape[0])
    options = TrackOptions(hand_length_mm=meta["hand_length_mm"], intrinsics=intr,
                           temporal=TemporalWeights() if temporal else None)
    return track(_source(images, meta["fps"]), options)


def accuracy(sample: Path, refine: bool) -> dict:
    """pose_figures of the joint fit and of the per-frame fit (same machine, same run)."""
    images = [f.image for f in open_source(sample / "video.mp4")]
    return {"joint": pose_figures(track_sample(sample, True, images), sample, refine),
            "per_frame": pose_figures(track_sample(sample, False, images), sample, refine)}


def _live_fps(images: list[np.ndarray], intrinsics, hand_length_mm: float, fps: float) -> float:
    """Frames a second of the live path (LiveTracker: MediaPipe, the per-frame fit, the causal
    filter, the shape fitted off the frame loop) over images."""
    tracker = LiveTracker(intrinsics, hand_length_mm)
    try:
        start = time.perf_counter()
        for i, im in enumerate(images):
            tracker.step(im, i / fps)
        return len(images) / (time.perf_counter() - start)
    finally:
        tracker.close()


def speed(sample: Path, runs: int) -> dict:
    """The live path's fps and the offline pose pass's (its joint fit over time included),
    each beside MediaPipe alone on the same frames in the same run."""
    images = [f.image for f in open_source(sample / "video.mp4")]
    meta = json.loads((sample / "truth.json").read_text())
    intr = load_intrinsics(sample / "intrinsics.json", images[0].shape[1], images[0].shape[0])
    fps_alone, fps_live, fps_pass, t = [], [], [], None
    for _ in range(runs):
        with HandDetector(video=True) as det:
            start = time.perf_counter()
            for im in images:
                det.detect(im)
            fps_alone.append(len(images) / (time.perf_counter() - start))
        fps_live.append(_live_fps(images, intr, meta["hand_length_mm"], meta["fps"]))
        t = track_sample(sample, True, images)
        fps_pass.append(t.fps)
    from vrmi.pipeline.offline import pose_bytes_per_frame

    alone = statistics.median(fps_alone)
    return {
        "frames": len(images),
        "fps_pipeline": statistics.median(fps_live),
        "fps_mediapipe_alone": alone,
        "fps_ratio": statistics.median(fps_live) / alone,
        "fps_ratio_offline_pose_pass": statistics.median(fps_pass) / alone,
        "fps_pipeline_runs": fps_live,
        "fps_offline_pose_pass_runs": fps_pass,
        "fps_mediapipe_alone_runs": fps_alone,
        "pose_bytes_per_frame": pose_bytes_per_frame(t),
        "reprojection_px_mean": float(np.nanmean(t.reprojection_px)),
    }


def real_video(seconds: float | None) -> dict:
    """Jitter on a real video (no truth): the fitted keypoints' in the image (median |second
    difference|, px per frame^2) against MediaPipe's raw landmarks', same video, same run;
    the joint fit and the per-frame fit. seconds: only the first seconds."""
    path = TESTDATA.parent / "video" / "mediapipe_samples" / "hand_landmarker_test_video.mp4"
    if not path.exists():
        return {"jitter_real_video_vs_mediapipe": "skipped: ../shared/testdata absent"}
    frames = list(open_source(path))
    fps = open_source(path).fps
    images = [f.image for f in frames[:int(seconds * fps) if seconds else None]]
    out: dict = {"real_video": path.name, "real_video_frames": len(images)}
    for name, temporal in (("", TemporalWeights()), ("_per_frame", None)):
        t = track(_source(images, fps), TrackOptions(temporal=temporal))
        K = t.header.intrinsics.K
        rest = t.model.rest(t.shape)
        fitted = [lbs.project(k, K) if k is not None else None for k in _keypoints(t.model, rest, t.frames)]
        raw = [f.keypoints2d for f in t.frames]
        seen = [k if r is not None else None for k, r in zip(fitted, raw)]  # the same frames
        out[f"jitter_real_video_px{name}"] = jitter(seen)
        out["jitter_real_video_px_mediapipe"] = jitter(raw)
        out[f"jitter_real_video_vs_mediapipe{name}"] = jitter(seen) / jitter(raw)
    return out


def _real_annotations():
    """(image path, keypoints (21, 2), visible (21,), bbox size px) of every real photo."""
    for folder, name in (("mmpose_freihand", "test_freihand.json"),
                         ("mmpose_onehand10k", "test_onehand10k.json")):
        path = TESTDATA / folder / name
        if not path.exists():
            continue
        doc = json.loads(path.read_text())
        files = {im["id"]: im["file_name"] for im in doc["images"]}
        for a in doc["annotations"]:
            kp = np.array(a["keypoints"], dtype=float).reshape(21, 3)
            yield TESTDATA / folder / files[a["image_id"]], kp[:, :2], kp[:, 2] > 0, max(a["bbox"][2:])


def real_photos(weights: FitWeights = FitWeights()) -> dict:
    """The fitted model's 2D error on the real photos and MediaPipe's, fitted with weights."""
    models = {side: load_hand_model(side) for side in ("right", "left")}
    fitted, mediapipe, per_kp, missed, n = [], [], [], 0, 0
    with HandDetector(video=False) as det:
        for path, gt, visible, box in _real_annotations():
            n += 1
            image = cv2.imread(str(path))
            d = det.detect(image)
            if d is None:
                missed += 1
                continue
            model = models[d.side]
            intr = default_intrinsics(image.shape[1], image.shape[0])
            fitter = make_fitter(model, intr.K, weights=weights)
            p = fitter.fit(d.keypoints2d, d.world)
            proj = lbs.project(fitter.keypoints_camera(p), intr.K)
            fitted.append(np.linalg.norm(proj - gt, axis=1)[visible].mean() / box)
            mediapipe.append(np.linalg.norm(d.keypoints2d - gt, axis=1)[visible].mean() / box)
            # Where the fit loses: per keypoint, its error less MediaPipe's (NaN where unseen).
            per_kp.append(np.where(visible, np.linalg.norm(proj - gt, axis=1)
                                   - np.linalg.norm(d.keypoints2d - gt, axis=1), np.nan) / box)
    if not n:
        return {"real_photos": "skipped: ../shared/testdata absent"}
    return {
        "real_photos": n,
        "real_photos_detected": n - missed,
        "real_2d_error_bbox_fitted": float(np.mean(fitted)),
        "real_2d_error_bbox_mediapipe": float(np.mean(mediapipe)),
        "real_2d_error_bbox_fitted_less_mediapipe_per_keypoint":
            np.round(np.nanmean(per_kp, axis=0), 4).tolist(),
        "real_2d_error_bbox_fitted_less_mediapipe_per_photo":
            np.round(np.subtract(fitted, mediapipe), 4).tolist(),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=4.0, help="of each synthetic sample (the demo's: 4)")
    ap.add_argument("--quick", action="store_true", help="one speed run, no silhouette refinement, "
                    "3 s of the real video")
    ap.add_argument("--real-photos", action="store_true", help="only the real photos' 2D error, "
                    "fitted as in use and with every keypoint alike (pose.json left as it is)")
    ap.add_argument("-o", "--output", default=str(ROOT / "out" / "bench" / "pose.json"))
    args = ap.parse_args()
    if args.real_photos:
        print(json.dumps({"in_use": real_photos(),
                          "every_keypoint_alike": real_photos(FitWeights(keypoint_sigma=None))},
                         indent=2))
        return 0
    sample = ROOT / "out" / "bench" / f"pose-sample-{args.seconds:g}s"
    if not (sample / "truth.json").exists():
        synthesize(sample, seconds=args.seconds)
    second = second_sample(ROOT / "out" / "bench" / f"pose-sample-second-{args.seconds:g}s", args.seconds)
    result = speed(sample, 1 if args.quick else args.runs)
    demo, other = accuracy(sample, not args.quick), accuracy(second, not args.quick)
    stored = "mesh_px_error" if args.quick else "mesh_px_error_refined"  # what vrmi process stores
    result.update({
        "mesh_px_error_est": demo["joint"][stored], "mesh_px_error_est_second": other["joint"][stored],
        "jitter_ratio_to_truth": demo["joint"]["jitter_ratio_to_truth"],
        "jitter_ratio_to_truth_second": other["joint"]["jitter_ratio_to_truth"],
        "pa_mpjpe_mm_synthetic": demo["joint"]["pa_mpjpe_mm"],
        "pa_mpjpe_mm_synthetic_second": other["joint"]["pa_mpjpe_mm"],
        "one_euro_lag_ms": demo["per_frame"]["lag_ms"],
        "one_euro_lag_ms_second": other["per_frame"]["lag_ms"],
        "frames_tracked_ratio_synthetic": demo["joint"]["frames_tracked_ratio"],
    })
    result.update(real_video(3.0 if args.quick else None))
    result.update(real_photos())
    result["detail"] = {"demo_sample": demo, "second_sample": other, "quick": args.quick}
    result["baseline_original_system"] = {"seconds_per_frame": 0.15, "bytes_per_frame": 2000}
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    if Path(args.output).exists():  # bench/process.py's speed figures, kept
        kept = json.loads(Path(args.output).read_text())
        result.update({k: v for k, v in kept.items() if k.startswith("process_realtime_factor")})
    Path(args.output).write_text(json.dumps(result, indent=2) + "\n")
    for k, v in result.items():
        if not k.endswith("_runs"):
            print(f"{k}: {v:.3f}" if isinstance(v, float) else f"{k}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
