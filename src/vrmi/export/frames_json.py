"""Per-frame keypoints as JSON: the fitted hand's 21 points in 3D and in the image.

Format "vrmi.frames/1":

    {
      "format": "vrmi.frames/1",
      "hand_model": "anny", "side": "right",
      "units": {"keypoints3d_m": "metres", "keypoints2d_px": "pixels"},
      "camera_space": "x right, y down, z forward; origin at the camera centre",
      "keypoint_names": ["wrist", "thumb_cmc", ...],          # 21
      "intrinsics": {"fx", "fy", "cx", "cy", "width", "height", "source"},
      "frames": [
        {"time_s": 0.0, "tracked": true,
         "keypoints3d_m": [[x, y, z], ...],                  # 21 x 3, camera space
         "keypoints2d_px": [[u, v], ...]},                   # 21 x 2, pixels
        {"time_s": 0.033, "tracked": false, "keypoints3d_m": null, "keypoints2d_px": null},
        ...
      ]
    }

The keypoints are those of the fitted model (HandModel.pose), not the raw
detections; 2D points are their pinhole projection with the intrinsics
(vrmi.hand.lbs.project, pixel centres at integer coordinates as in K).
Coordinates are rounded to 0.1 µm and 1e-4 px.
"""

from __future__ import annotations

import json
import os

import numpy as np

from vrmi.errors import VrmiError
from vrmi.files import write_atomic
from vrmi.hand import lbs
from vrmi.hand.model import KEYPOINT_NAMES, HandModel, HandShape
from vrmi.records import Intrinsics

FORMAT = "vrmi.frames/1"
_M_DECIMALS = 7
_PX_DECIMALS = 4


def write_frames_json(
    path: str | os.PathLike,
    model: HandModel,
    shape: HandShape,
    intrinsics: Intrinsics,
    times: np.ndarray,
    tracked: np.ndarray,
    quats: np.ndarray,
    translations: np.ndarray,
) -> None:
    """Write every frame's keypoints, atomically.

    times: (N,) seconds; tracked: (N,) bool; quats: (N, J, 4) local rotations
    (x, y, z, w); translations: (N, 3) wrist positions in camera space, metres.
    Rows of untracked frames are ignored (they may hold NaN) and written as
    null keypoints. Raises VrmiError on bad input or when the file cannot be
    written.
    """
    doc = frames_document(model, shape, intrinsics, times, tracked, quats, translations)
    text = json.dumps(doc, allow_nan=False, separators=(",", ":"))
    write_atomic(path, (text + "\n").encode("utf-8"))


def frames_document(
    model: HandModel,
    shape: HandShape,
    intrinsics: Intrinsics,
    times: np.ndarray,
    tracked: np.ndarray,
    quats: np.ndarray,
    translations: np.ndarray,
) -> dict:
    """The JSON document write_frames_json writes, as plain Python objects."""
    times = np.asarray(times, dtype=np.float64)
    tracked = np.asarray(tracked)
    quats = np.asarray(quats, dtype=np.float64)
    translations = np.asarray(translations, dtype=np.float64)
    J = model.num_joints
    if times.ndim != 1:
        raise VrmiError(f"frames export: times has shape {times.shape}, expected (N,)")
    N = len(times)
    if tracked.shape != (N,) or tracked.dtype.kind not in "bui":
        raise VrmiError(f"frames export: tracked must be (N,) booleans, got {tracked.dtype} "
                        f"{tracked.shape} for {N} times")
    tracked = tracked.astype(bool)
    if quats.shape != (N, J, 4):
        raise VrmiError(f"frames export: quats has shape {quats.shape}, expected {(N, J, 4)}")
    if translations.shape != (N, 3):
        raise VrmiError(f"frames export: translations has shape {translations.shape}, "
                        f"expected {(N, 3)}")
    if not np.all(np.isfinite(times)):
        raise VrmiError("frames export: times contains NaN or infinite values")
    idx = np.flatnonzero(tracked)
    if not (np.all(np.isfinite(quats[idx])) and np.all(np.isfinite(translations[idx]))):
        raise VrmiError("frames export: a tracked frame has NaN or infinite quats/translation")
    if np.any(np.linalg.norm(quats[idx], axis=-1) < 1e-6):
        raise VrmiError("frames export: a tracked frame has a zero quaternion")

    rest = model.rest(shape)
    kp3 = np.empty((len(idx), 21, 3))
    for s in range(0, len(idx), 1024):  # batched forward kinematics, bounded memory
        chunk = idx[s:s + 1024]
        kp3[s:s + 1024] = model.keypoints(rest, lbs.quat_to_rotmat(quats[chunk]))
    kp3 += translations[idx][:, None, :]
    kp2 = lbs.project(kp3, intrinsics.K)
    if not np.all(np.isfinite(kp2)):
        raise VrmiError("frames export: a keypoint projects to infinity")
    kp3_r = np.round(kp3, _M_DECIMALS).tolist()
    kp2_r = np.round(kp2, _PX_DECIMALS).tolist()

    frames: list[dict] = []
    k = 0
    for i in range(N):
        if tracked[i]:
            frames.append({"time_s": float(times[i]), "tracked": True,
                           "keypoints3d_m": kp3_r[k], "keypoints2d_px": kp2_r[k]})
            k += 1
        else:
            frames.append({"time_s": float(times[i]), "tracked": False,
                           "keypoints3d_m": None, "keypoints2d_px": None})
    return {
        "format": FORMAT,
        "hand_model": model.name,
        "side": model.side,
        "units": {"keypoints3d_m": "metres", "keypoints2d_px": "pixels"},
        "camera_space": "x right, y down, z forward; origin at the camera centre",
        "keypoint_names": list(KEYPOINT_NAMES),
        "intrinsics": {
            "fx": float(intrinsics.fx), "fy": float(intrinsics.fy),
            "cx": float(intrinsics.cx), "cy": float(intrinsics.cy),
            "width": int(intrinsics.width), "height": int(intrinsics.height),
            "source": str(intrinsics.source),
        },
        "frames": frames,
    }
