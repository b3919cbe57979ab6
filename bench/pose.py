"""Pose pipeline benchmark: speed against MediaPipe alone, accuracy, wire size.

    .venv/bin/python bench/pose.py [--runs 3] [--seconds 8]

Writes out/bench/pose.json. Speed is measured on the same in-memory frames in
the same run, alternating MediaPipe alone and the whole pipeline, and the
figure is the ratio of the medians: this machine is shared and noisy.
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
from vrmi.hand import lbs, load_hand_model
from vrmi.pose import TrackOptions, track
from vrmi.pose.detector import HandDetector
from vrmi.pose.fit import make_fitter
from vrmi.synth import synthesize

ROOT = Path(__file__).resolve().parents[1]
TESTDATA = ROOT.parent / "shared" / "testdata" / "hands"


def _source(images: list[np.ndarray], fps: float) -> FrameSource:
    h, w = images[0].shape[:2]
    return FrameSource("bench", (Frame(i, i / fps, im) for i, im in enumerate(images)), w, h, fps,
                       len(images))


def speed_and_accuracy(sample: Path, runs: int) -> dict:
    images = [f.image for f in open_source(sample / "video.mp4")]
    truth = np.load(sample / "truth.npz")
    meta = json.loads((sample / "truth.json").read_text())
    intr = load_intrinsics(sample / "intrinsics.json", images[0].shape[1], images[0].shape[0])
    options = TrackOptions(hand_length_mm=meta["hand_length_mm"], intrinsics=intr)
    fps_alone, fps_pipe, t = [], [], None
    for _ in range(runs):
        with HandDetector(video=True) as det:
            start = time.perf_counter()
            for im in images:
                det.detect(im)
            fps_alone.append(len(images) / (time.perf_counter() - start))
        t = track(_source(images, meta["fps"]), options)
        fps_pipe.append(t.fps)
    ok = np.array([f.tracked for f in t.frames])
    rest = t.model.rest(t.shape)
    kp = np.array([t.model.pose(rest, f.quats, f.translation)[1] for f in t.frames if f.tracked])
    from vrmi.pipeline.offline import pose_bytes_per_frame

    return {
        "frames": len(images),
        "fps_pipeline": statistics.median(fps_pipe),
        "fps_mediapipe_alone": statistics.median(fps_alone),
        "fps_ratio": statistics.median(fps_pipe) / statistics.median(fps_alone),
        "fps_pipeline_runs": fps_pipe,
        "fps_mediapipe_alone_runs": fps_alone,
        "pose_bytes_per_frame": pose_bytes_per_frame(t),
        "reprojection_px_mean": float(np.nanmean(t.reprojection_px)),
        "pa_mpjpe_mm_synthetic": 1000 * pa_mpjpe(kp, truth["keypoints3d"][ok]),
        "frames_tracked_ratio_synthetic": float(ok.mean()),
    }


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


def real_photos() -> dict:
    models = {side: load_hand_model(side) for side in ("right", "left")}
    fitted, mediapipe, missed, n = [], [], 0, 0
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
            fitter = make_fitter(model, intr.K)
            p = fitter.fit(d.keypoints2d, d.world)
            proj = lbs.project(fitter.keypoints_camera(p), intr.K)
            fitted.append(np.linalg.norm(proj - gt, axis=1)[visible].mean() / box)
            mediapipe.append(np.linalg.norm(d.keypoints2d - gt, axis=1)[visible].mean() / box)
    if not n:
        return {"real_photos": "skipped: ../shared/testdata absent"}
    return {
        "real_photos": n,
        "real_photos_detected": n - missed,
        "real_2d_error_bbox_fitted": float(np.mean(fitted)),
        "real_2d_error_bbox_mediapipe": float(np.mean(mediapipe)),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("-o", "--output", default=str(ROOT / "out" / "bench" / "pose.json"))
    args = ap.parse_args()
    sample = ROOT / "out" / "bench" / f"pose-sample-{args.seconds:g}s"
    if not (sample / "truth.json").exists():
        synthesize(sample, seconds=args.seconds)
    result = speed_and_accuracy(sample, args.runs)
    result.update(real_photos())
    result["baseline_original_system"] = {"seconds_per_frame": 0.15, "bytes_per_frame": 2000}
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    Path(args.output).write_text(json.dumps(result, indent=2) + "\n")
    for k, v in result.items():
        if not k.endswith("_runs"):
            print(f"{k}: {v:.3f}" if isinstance(v, float) else f"{k}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
