"""The fitted hand drawn over input frames: overlay videos and contact sheets."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

from vrmi.errors import VrmiError
from vrmi.hand import KEYPOINT_BONES, HandModel, RestHand, lbs

_FINGER_COLOURS = [(60, 60, 230), (60, 200, 240), (80, 220, 80), (230, 160, 60), (200, 80, 200)]


def draw_hand(image: np.ndarray, model: HandModel, rest: RestHand, quats: np.ndarray,
              translation: np.ndarray, K: np.ndarray) -> np.ndarray:
    """A copy of image (H, W, 3) BGR with the posed mesh (translucent) and skeleton."""
    verts, kp = model.pose(rest, quats, translation)
    v2 = lbs.project(verts, K)
    out = image.copy()
    layer = image.copy()
    # Faces seen from the camera, as filled shading: where the model covers the hand.
    tri = verts[model.faces]
    facing = np.einsum("fc,fc->f", np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), tri[:, 0]) < 0
    polys = np.round(v2[model.faces[facing]] * 4).astype(np.int32)
    cv2.fillPoly(layer, list(polys), (200, 170, 120), lineType=cv2.LINE_AA, shift=2)
    cv2.polylines(layer, list(polys), True, (120, 90, 50), 1, cv2.LINE_AA, shift=2)
    out = cv2.addWeighted(layer, 0.45, out, 0.55, 0)
    k2 = lbs.project(kp, K)
    for b, (a, c) in enumerate(KEYPOINT_BONES):
        colour = _FINGER_COLOURS[b // 4]
        cv2.line(out, tuple(np.round(k2[a]).astype(int)), tuple(np.round(k2[c]).astype(int)),
                 colour, 2, cv2.LINE_AA)
    for p in k2:
        cv2.circle(out, tuple(np.round(p).astype(int)), 3, (255, 255, 255), -1, cv2.LINE_AA)
    return out


def label(image: np.ndarray, text: str) -> np.ndarray:
    cv2.putText(image, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(image, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return image


def contact_sheet(images: list[np.ndarray], columns: int = 4, width: int = 1280) -> np.ndarray:
    """Tile equally sized images into one picture `width` pixels wide."""
    h, w = images[0].shape[:2]
    rows = -(-len(images) // columns)
    sheet = np.zeros((rows * h, columns * w, 3), np.uint8)
    for i, im in enumerate(images):
        r, c = divmod(i, columns)
        sheet[r * h:(r + 1) * h, c * w:(c + 1) * w] = im
    return cv2.resize(sheet, (width, int(round(sheet.shape[0] * width / sheet.shape[1]))),
                      interpolation=cv2.INTER_AREA)


def write_video(path: str | Path, frames: Iterable[np.ndarray], fps: float) -> None:
    """mp4v video, written under a temporary name and renamed when complete."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    writer = None
    try:
        for f in frames:
            if writer is None:
                writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter.fourcc(*"mp4v"), fps,
                                         (f.shape[1], f.shape[0]))
            writer.write(f)
        if writer is None:
            raise VrmiError(f"{path}: no frames to write")
        writer.release()
        tmp.replace(path)
    except BaseException:
        if writer is not None:
            writer.release()
        tmp.unlink(missing_ok=True)  # a cut-off video must not be left behind
        raise
