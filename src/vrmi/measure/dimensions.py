"""The hand's size (from the fitted shape at rest), its span, and thumb opposition."""

from __future__ import annotations

import numpy as np

from vrmi.hand.model import FINGERS
from vrmi.measure.motion import not_enough

# Kapandji's opposition scale, in its spirit: the places the thumb tip reaches, in order,
# as (level, name, keypoints whose mean marks it). Level 10, the distal palmar crease, is
# placed a quarter of the way from the ring and little MCPs to the wrist.
OPPOSITION_TARGETS: tuple[tuple[int, str, tuple[int, ...]], ...] = (
    (1, "index proximal phalanx", (5, 6)), (2, "index middle phalanx", (6, 7)),
    (3, "index tip", (8,)), (4, "middle tip", (12,)), (5, "ring tip", (16,)),
    (6, "little tip", (20,)), (7, "little DIP crease", (19,)), (8, "little PIP crease", (18,)),
    (9, "little MCP crease", (17,)), (10, "distal palmar crease", (13, 17, 13, 17, 13, 17, 0)),
)
# The thumb tip "reaches" a place within this share of the hand's length (2 cm of a 18 cm
# hand): the keypoints lie inside the fingers, a finger's thickness apart at contact.
CONTACT_SHARE = 0.11


def hand_dimensions(rest_keypoints: np.ndarray, scale_source: str) -> dict:
    """rest_keypoints: (21, 3), the fitted shape at rest, metres; scale_source: the session
    header's.

    Hand length: wrist keypoint to middle fingertip. Breadth: between the index and little
    MCP joint centres (narrower than a caliper across the skin). Finger lengths: MCP keypoint
    to fingertip along the bones (the thumb's from its MCP). Absolute only where the scale
    came from the patient's measured hand length, which is then the input, not a finding.
    """
    kp = rest_keypoints
    lengths = {}
    for f, name in enumerate(FINGERS):
        chain = kp[[2, 3, 4]] if f == 0 else kp[4 * f + 1: 4 * f + 5]
        lengths[name] = 1000 * float(np.linalg.norm(np.diff(chain, axis=0), axis=1).sum())
    relative = scale_source != "user-hand-length"
    return {
        "status": "ok", "scale_source": scale_source, "relative": relative,
        "note": ("relative: the scale is the model's average hand; ratios hold, sizes do not"
                 if relative else "hand length is the patient's measured input; the rest follow from it"),
        "hand_length_mm": 1000 * float(np.linalg.norm(kp[12] - kp[0])),
        "hand_breadth_mm": 1000 * float(np.linalg.norm(kp[5] - kp[17])),
        "finger_length_mm": lengths,
    }


def finger_span(times: np.ndarray, frames: np.ndarray, keypoints: np.ndarray, relative: bool) -> dict:
    """The widest thumb-tip to little-tip distance. keypoints: (N, 21, 3) metres, NaN where lost."""
    d = np.linalg.norm(keypoints[:, 4] - keypoints[:, 20], axis=-1)
    if not np.isfinite(d).any():
        return not_enough("no tracked frame")
    i = int(np.nanargmax(d))
    return {"status": "ok", "span_mm": 1000 * float(d[i]), "frame": int(frames[i]),
            "time_s": float(times[i]), "relative": relative}


def opposition_score(times: np.ndarray, frames: np.ndarray, keypoints: np.ndarray,
                     hand_length_m: float) -> dict:
    """The furthest place on the opposition scale the thumb tip came within contact of.
    keypoints: (N, 21, 3) metres, NaN where lost; hand_length_m: the rest hand's length."""
    ok = np.isfinite(keypoints).all(axis=(1, 2))
    if not ok.any():
        return not_enough("no tracked frame")
    kp = keypoints[ok]
    reached = None
    for level, name, points in OPPOSITION_TARGETS:
        d = np.linalg.norm(kp[:, 4] - kp[:, list(points)].mean(axis=1), axis=-1)
        if d.min() <= CONTACT_SHARE * hand_length_m:
            i = int(np.argmin(d))
            reached = {"level": level, "place": name, "frame": int(frames[ok][i]),
                       "time_s": float(times[ok][i]), "distance_mm": 1000 * float(d[i])}
    if reached is None:
        return {"status": "ok", "score": 0, "place": "none reached", "scale": "Kapandji (0-10), approximated"}
    return {"status": "ok", "score": reached["level"], **reached, "scale": "Kapandji (0-10), approximated"}


def composite_flexion(times: np.ndarray, frames: np.ndarray, keypoints: np.ndarray, relative: bool) -> dict:
    """Per finger, the closest its tip came to the distal palmar crease (full composite
    flexion reads near 0). keypoints: (N, 21, 3) metres, NaN where lost.

    The crease is placed on the palm a quarter of the way from the finger's MCP keypoint to
    the wrist's; keypoints are joint centres, so a tip touching the crease reads about a
    finger's thickness (1-2 cm) rather than 0.
    """
    ok = np.isfinite(keypoints).all(axis=(1, 2))
    if not ok.any():
        return {f: not_enough("no tracked frame") for f in FINGERS[1:]}
    kp = keypoints[ok]
    out = {}
    for f, name in enumerate(FINGERS[1:], start=1):
        mcp, tip = kp[:, 4 * f + 1], kp[:, 4 * f + 4]
        d = np.linalg.norm(tip - (mcp + 0.25 * (kp[:, 0] - mcp)), axis=-1)
        i = int(np.argmin(d))
        out[name] = {"status": "ok", "distance_mm": 1000 * float(d[i]), "frame": int(frames[ok][i]),
                     "time_s": float(times[ok][i]), "relative": relative}
    return out
