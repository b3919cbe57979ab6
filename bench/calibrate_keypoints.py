"""Calibrate where the model's 21 keypoints sit relative to its joints.

A rig's rotation centres are not the landmarks that keypoint detectors and
hand datasets mark (Anny's wrist bone starts ~14 mm before MediaPipe's wrist,
its finger bones ~9 mm past the knuckle MediaPipe marks). This renders a
calibration sequence (its own shape, skin and seed, never the demo sample's),
runs MediaPipe on it, and solves, per keypoint, the offset in its attached
bone's frame that best explains the detections in 2D over all frames.
Prints the table that vrmi.hand.anny_hand.KEYPOINT_OFFSETS_MM holds.

--sigma SEED... instead measures how far each of MediaPipe's landmarks errs from
the model's keypoints (the offsets in use) on renders of other seeds (their own
shapes, skins and backgrounds: neither the calibration's, the demo sample's
(seed 0) nor the test photos): the median over all frames, a fraction of the
hand's box. Prints the table that vrmi.pose.fit.KEYPOINT_SIGMA_2D holds.

    .venv/bin/python bench/calibrate_keypoints.py [--side right] [--sigma 202 303 404 505 606]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import least_squares

from vrmi.capture import open_source
from vrmi.hand import KEYPOINT_NAMES, lbs, load_hand_model
from vrmi.pose.detector import HandDetector
from vrmi.synth import synthesize


def _offset_residual(o: np.ndarray, base: np.ndarray, r_att: np.ndarray, target: np.ndarray,
                     scale: float, K: np.ndarray) -> np.ndarray:
    """Pixel error of one keypoint over N frames moved by offset o (3,) in its joint's frame:
    base (N, 3) its rest-attached position, r_att (N, 3, 3) the joint's rotation, target (N, 2)."""
    moved = base + np.einsum("nab,b->na", r_att, o * scale)
    return (lbs.project(moved, K) - target).ravel()


def keypoint_sigma(side: str, seeds: list[int]) -> np.ndarray:
    """(21,) MediaPipe's median 2D distance to the model's keypoints over the renders of
    seeds (the demo's choreography), each frame's a fraction of its true keypoints' box."""
    errors = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            folder = synthesize(Path(tmp) / str(seed), seconds=4.0, side=side, seed=seed)
            truth = np.load(folder / "truth.npz")["keypoints2d"]
            with HandDetector(video=True) as det:
                for frame in open_source(folder / "video.mp4"):
                    d = det.detect(frame.image)
                    if d is not None:
                        gt = truth[frame.index]
                        errors.append(np.linalg.norm(d.keypoints2d - gt, axis=1) / np.ptp(gt, axis=0).max())
    return np.median(errors, axis=0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--side", default="right")
    ap.add_argument("--seed", type=int, default=101)
    ap.add_argument("--sigma", type=int, nargs="+", metavar="SEED",
                    help="measure MediaPipe's error per keypoint on these seeds' renders")
    args = ap.parse_args()
    if args.sigma:
        sigma = keypoint_sigma(args.side, args.sigma)
        print(f"KEYPOINT_SIGMA_2D = ({', '.join(f'{s:.3f}' for s in sigma)})")
        return
    model = load_hand_model(args.side)
    model = dataclasses.replace(model, keypoint_offsets=np.zeros((21, 3)))
    with tempfile.TemporaryDirectory() as tmp:
        synthesize(tmp, seconds=6.0, side=args.side, seed=args.seed, model=model)
        truth = dict(np.load(f"{tmp}/truth.npz"))
        cap = cv2.VideoCapture(f"{tmp}/video.mp4")
        detections = []
        with HandDetector(video=True) as det:
            while True:
                ok, frame = cap.read()
                if not ok:
                    break
                detections.append(det.detect(frame))
    from vrmi.hand import HandShape

    shape = HandShape(truth["betas"], float(truth["scale"]))
    rest = model.rest(shape)
    rots, _ = lbs.forward_kinematics(lbs.quat_to_rotmat(truth["quats"]), rest.joints, model.parents)
    K = np.array([[560.0, 0, 320], [0, 560.0, 240], [0, 0, 1]])
    found = [i for i, d in enumerate(detections) if d is not None]
    attach = model._keypoint_joint
    print(f"{len(found)} of {len(detections)} frames detected")
    print("KEYPOINT_OFFSETS_MM = np.array([")
    for k in range(21):
        r_att = rots[found][:, attach[k]]  # (N, 3, 3)
        base = truth["keypoints3d"][found, k]
        target = np.array([detections[i].keypoints2d[k] for i in found])

        o = least_squares(_offset_residual, np.zeros(3), loss="soft_l1", f_scale=3.0,
                          args=(base, r_att, target, shape.scale, K)).x
        print(f"    [{o[0]*1000:6.1f}, {o[1]*1000:6.1f}, {o[2]*1000:6.1f}],  # {KEYPOINT_NAMES[k]}")
    print("])")


if __name__ == "__main__":
    main()
