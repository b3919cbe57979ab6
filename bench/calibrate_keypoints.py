"""Calibrate where the model's 21 keypoints sit relative to its joints.

A rig's rotation centres are not the landmarks that keypoint detectors and
hand datasets mark (Anny's wrist bone starts ~14 mm before MediaPipe's wrist,
its finger bones ~6 mm past the knuckle MediaPipe marks). This renders a
calibration set, runs MediaPipe on it, and solves, per keypoint, the offset in
its attached bone's frame that best explains the detections in 2D over all
frames. Prints the table that vrmi.hand.anny_hand.KEYPOINT_OFFSETS_MM holds.

The set is five clips of their own hand shapes, lengths, skins and seeds, and
neither of bench/pose.py's samples: the demo's choreography seen from the front and
from 35 degrees further off at 0.57 m, bench/clinical.py's range of motion seen from
60 and -20 degrees, and its tapping (720 frames). Where MediaPipe marks a landmark
depends on the view: a table fitted on the demo's choreography alone put the second
sample's wrist 24 mm off and its hand 10 % too near the camera (docs/pose_accuracy.md).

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
import sys
import tempfile
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from vrmi.capture import open_source
from vrmi.hand import KEYPOINT_NAMES, HandShape, lbs, load_hand_model
from vrmi.hand.articulation import build_articulation
from vrmi.pose.detector import HandDetector
from vrmi.synth import synthesize
from vrmi.synth.sample import motion

sys.path.insert(0, str(Path(__file__).resolve().parent))
import clinical  # noqa: E402  bench/clinical.py: its render and motions, not a copy

K = np.array([[560.0, 0, 320], [0, 560.0, 240], [0, 0, 1]])


def _yawed(p: np.ndarray, yaw_deg: float) -> np.ndarray:
    q = p.copy()
    q[:, :3] = (Rotation.from_euler("y", yaw_deg, degrees=True) * Rotation.from_rotvec(p[:, :3])).as_rotvec()
    return q


def clips(lower: np.ndarray, upper: np.ndarray) -> dict[str, tuple[np.ndarray, int]]:
    """name -> (params (N, 28), seed of its hand shape, length and skin)."""
    t4, t6 = np.arange(120) / clinical.FPS, np.arange(180) / clinical.FPS
    demo = motion(t6, 6.0, lower, upper)
    far = _yawed(demo, -35)
    far[:, 3] -= 0.04
    far[:, 5] += 0.12
    wide = clinical.rom_motion(t4, yaw_deg=60)
    wide[:, 3:6] = [0.03, 0.06, 0.5]
    other = clinical.rom_motion(t4, yaw_deg=-20)
    other[:, 3:6] = np.stack([-0.04 + 0.03 * np.sin(t4), np.full_like(t4, 0.04), 0.55 + 0.04 * np.cos(t4)], 1)
    return {"demo choreography": (demo, 101), "demo choreography, -35 degrees, far": (far, 102),
            "range of motion, 60 degrees": (wide, 103), "range of motion, -20 degrees, far": (other, 104),
            "tapping": (clinical.tapping_motion(t4), 105)}


def _offset(base: np.ndarray, r_att: np.ndarray, target: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """The offset (3,) in the joint's frame that best moves one keypoint onto its detections:
    base (N, 3) its rest-attached position, r_att (N, 3, 3) the joint's rotation, target (N, 2)
    px, scale (N,) each frame's hand scale."""
    def residual(o: np.ndarray) -> np.ndarray:
        moved = base + np.einsum("nab,b->na", r_att, o) * scale[:, None]
        return (lbs.project(moved, K) - target).ravel()

    return least_squares(residual, np.zeros(3), loss="soft_l1", f_scale=3.0).x


def _clip_frames(model, art, params: np.ndarray, seed: int, folder: Path):
    """Render and detect one clip -> (keypoints without offsets (n, 21, 3), joint rotations
    (n, J, 3, 3), detections (n, 21, 2), scale (n,)) of its detected frames."""
    rng = np.random.default_rng(seed)
    shape = model.with_length(HandShape(rng.normal(0, 0.9, model.num_betas)), rng.uniform(0.16, 0.2))
    clinical.render(folder, params, model, shape, seed)
    with HandDetector(video=True) as det:
        found = [det.detect(f.image) for f in open_source(folder / "video.mp4")]
    rest = model.rest(shape)
    quats = art.quats(params)
    rots, _ = lbs.forward_kinematics(lbs.quat_to_rotmat(quats), rest.joints, model.parents)
    kp = np.stack([model.pose(rest, q, t)[1] for q, t in zip(quats, params[:, 3:6])])
    seen = [i for i, d in enumerate(found) if d is not None]
    targets = np.stack([found[i].keypoints2d for i in seen])
    return kp[seen], rots[seen], targets, np.full(len(seen), shape.scale)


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
    ap.add_argument("--sigma", type=int, nargs="+", metavar="SEED",
                    help="measure MediaPipe's error per keypoint on these seeds' renders")
    args = ap.parse_args()
    if args.sigma:
        sigma = keypoint_sigma(args.side, args.sigma)
        print(f"KEYPOINT_SIGMA_2D = ({', '.join(f'{s:.3f}' for s in sigma)})")
        return
    model = load_hand_model(args.side)
    model = dataclasses.replace(model, keypoint_offsets=np.zeros((21, 3)))
    art = build_articulation(model)
    parts = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, (params, seed)) in enumerate(clips(art.lower, art.upper).items()):
            folder = Path(tmp) / str(i)
            folder.mkdir()
            parts.append(_clip_frames(model, art, params, seed, folder))
            print(f"{name}: {len(parts[-1][0])} of {len(params)} frames detected", file=sys.stderr)
    kp, rots, targets, scale = (np.concatenate(p) for p in zip(*parts))
    attach = model.keypoint_joints
    print("KEYPOINT_OFFSETS_MM = np.array([")
    for k in range(21):
        o = _offset(kp[:, k], rots[:, attach[k]], targets[:, k], scale)
        print(f"    [{o[0]*1000:6.1f}, {o[1]*1000:6.1f}, {o[2]*1000:6.1f}],  # {KEYPOINT_NAMES[k]}")
    print("])")


if __name__ == "__main__":
    main()
