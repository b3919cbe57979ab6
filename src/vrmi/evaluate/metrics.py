"""Keypoint error metrics, as the hand-pose literature defines them."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from vrmi.errors import VrmiError
from vrmi.hand import HandShape, lbs, load_hand_model
from vrmi.recording import Session


def procrustes_align(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Similarity-align pred (K, 3) to truth (K, 3): rotation, scale, translation."""
    mp, mt = pred.mean(0), truth.mean(0)
    p, t = pred - mp, truth - mt
    u, s, vt = np.linalg.svd(p.T @ t)
    d = np.sign(np.linalg.det(u @ vt))
    s[-1] *= d
    u[:, -1] *= d
    r = u @ vt
    scale = s.sum() / (p**2).sum()
    return scale * p @ r + mt


def mpjpe(pred: np.ndarray, truth: np.ndarray) -> float:
    """Mean per-joint position error: (N, K, 3) x 2 -> same unit as input."""
    return float(np.linalg.norm(pred - truth, axis=-1).mean())


def pa_mpjpe(pred: np.ndarray, truth: np.ndarray) -> float:
    aligned = np.stack([procrustes_align(p, t) for p, t in zip(pred, truth)])
    return mpjpe(aligned, truth)


def session_keypoints(session: Session, mano_path: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The fitted model's keypoints: (N, 21, 3) camera space and (N, 21, 2) pixels, NaN where lost."""
    h = session.hand_header()
    model = load_hand_model(h.side, mano_path)
    rest = model.rest(HandShape(h.betas, h.scale))
    n = len(session)
    kp3d = np.full((n, 21, 3), np.nan)
    for i, f in enumerate(session.frames):
        if f.tracked and f.quats is not None:
            kp3d[i] = model.pose(rest, f.quats, f.translation)[1]
    return kp3d, lbs.project(kp3d, h.intrinsics.K)


def true_keypoints(folder: Path, truth: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """A rendered sample's true keypoints, (N, 21, 3) and (N, 21, 2) px, from its true poses by
    the hand model as it is now: the stored ones hold the keypoint offsets (hand/anny_hand.py)
    of when the sample was rendered, and a recalibration moves them. Stored ones are kept
    for a sample of another model or without its intrinsics."""
    meta = json.loads((folder / "truth.json").read_text()) if (folder / "truth.json").exists() else {}
    if not {"side", "hand_model"} <= meta.keys() or not (folder / "intrinsics.json").exists():
        return truth["keypoints3d"], truth["keypoints2d"]
    model = load_hand_model(meta["side"])
    if model.name != meta["hand_model"]:
        return truth["keypoints3d"], truth["keypoints2d"]
    rest = model.rest(HandShape(truth["betas"], float(truth["scale"])))
    kp3d = np.stack([model.pose(rest, q, t)[1] for q, t in zip(truth["quats"], truth["translations"])])
    c = json.loads((folder / "intrinsics.json").read_text())
    K = np.array([[c["fx"], 0, c["cx"]], [0, c["fy"], c["cy"]], [0, 0, 1]])
    return kp3d, lbs.project(kp3d, K)


def evaluate(session: Session, truth_dir: str | Path) -> dict:
    """mpjpe_mm, pa_mpjpe_mm, keypoints2d_px_mean (over every frame with a pose, filled ones
    included: what the user gets), frames_tracked_ratio (frames the hand was seen in: a frame
    the motion prior filled is not tracked) and frames_filled_ratio."""
    path = Path(truth_dir) / "truth.npz"
    try:
        truth = np.load(path)
    except (OSError, ValueError) as e:
        raise VrmiError(f"{path}: cannot read ground truth ({e})") from None
    if len(truth["times"]) != len(session):
        raise VrmiError(f"{path}: {len(truth['times'])} frames of truth, session has {len(session)}")
    kp3d, kp2d = session_keypoints(session)
    true3d, true2d = true_keypoints(Path(truth_dir), truth)
    ok = session.tracked
    filled = np.array([f.filled for f in session.frames], dtype=bool)
    if not ok.any():
        raise VrmiError(f"{session.path}: no tracked frame to evaluate")
    return {
        "mpjpe_mm": 1000 * mpjpe(kp3d[ok], true3d[ok]),
        "pa_mpjpe_mm": 1000 * pa_mpjpe(kp3d[ok], true3d[ok]),
        "keypoints2d_px_mean": float(np.linalg.norm(kp2d[ok] - true2d[ok], axis=-1).mean()),
        "frames_tracked_ratio": float((ok & ~filled).mean()),
        "frames_filled_ratio": float(filled.mean()),
        "frames": int(len(ok)),
    }
