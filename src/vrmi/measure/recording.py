"""Every measure of one recording, from its poses: the stage's one entry point."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vrmi.hand import HandModel, HandShape
from vrmi.hand.articulation import build_articulation
from vrmi.hand.model import FINGERS
from vrmi.measure import angles as am
from vrmi.measure.dimensions import composite_flexion, finger_span, hand_dimensions, opposition_score
from vrmi.measure.motion import LOW_CONFIDENCE, active_rom, total_active_motion
from vrmi.measure.normals import NORMAL_ROM, ROM_SOURCE, TAM_SOURCE
from vrmi.measure.tapping import finger_tapping
from vrmi.measure.tremor import tremor

WRIST = {"status": "not defined",
         "reason": "the 21 keypoints have no forearm point and a session keeps the hand's rotation "
                   "relative to the camera, not to the forearm: no wrist flexion or deviation"}
_TIPS = {name: 4 + 4 * f for f, name in enumerate(FINGERS)}


@dataclass(frozen=True)
class Detected:
    """The detector's own keypoints of a recording (a session's keypoints2d): no smoothing or
    fit has touched them, whichever ran."""

    keypoints2d: np.ndarray  # (N, 21, 2) pixels, NaN where none
    fx: float  # focal lengths, pixels
    fy: float


@dataclass(frozen=True)
class Measured:
    """One recording measured: per-frame series (N frames) and the per-recording measures."""

    times: np.ndarray  # (N,) seconds
    frames: np.ndarray  # (N,) input frame numbers
    angles: np.ndarray  # (N, 22) degrees in angles.ANGLES' order, NaN where lost
    confidence: np.ndarray  # (N, 22) in [0, 1]
    keypoints: np.ndarray  # (N, 21, 3) camera space, metres, NaN where lost
    measures: dict  # plain JSON (docs/measures.md)


def across_image(points: np.ndarray) -> np.ndarray:
    """(N, 3) camera-space points -> (N, 2) their motion across the image, in metres at their
    median depth. One camera places a point across the image to a pixel but in depth only
    loosely (the fit's depth jitters by millimetres from frame to frame), so tremor is read
    from the motion the camera sees: a tremor wholly along the line of sight is not measured."""
    depth = np.nanmedian(points[:, 2]) if np.isfinite(points[:, 2]).any() else 1.0
    return points[:, :2] / points[:, 2:3] * depth


def tremor_track(keypoints: np.ndarray, tracked: np.ndarray, tip: int,
                 detected: Detected | None) -> tuple[np.ndarray, str]:
    """(N, 2) a fingertip's motion across the image, metres at its median depth, and its source.

    From the detector's keypoints where the session has them: smoothing (a One Euro filter, a
    whole-sequence fit) damps a 6 Hz tremor, the detections are as the camera saw them. A
    tracked frame without its detection (the offline fit's "filled" frames, not seen) counts
    as a lost one (tremor bridges a short loss, and reads the longest stretch). The fitted
    hand's depth only sets the scale (its median, which smoothing leaves alone). With no
    detections at all (true poses, sessions without them): from the fitted hand."""
    if detected is not None and np.isfinite(detected.keypoints2d[tracked, tip]).any():
        depth = np.nanmedian(keypoints[:, tip, 2])
        return detected.keypoints2d[:, tip] / np.array([detected.fx, detected.fy]) * depth, "detections"
    return across_image(keypoints[:, tip]), "fitted hand"


def _tremor(times: np.ndarray, keypoints: np.ndarray, tracked: np.ndarray, detected: Detected | None) -> dict:
    out = {}
    for f, tip in _TIPS.items():
        track, source = tremor_track(keypoints, tracked, tip, detected)
        out[f] = tremor(times, track) | {"source": source}
    return out


def _tam(rom: dict) -> dict:
    out = {f: total_active_motion([rom[f"{f}_{j}_flexion"] for j in ("mcp", "pip", "dip")])
           for f in FINGERS[1:]}
    out["thumb"] = total_active_motion([rom["thumb_mcp_flexion"], rom["thumb_ip_flexion"]], graded=False)
    return out


def _caveats(scale_source: str, intrinsics_source: str, rom: dict, at_limit_share: dict) -> list[str]:
    out = ["Occlusion is not recorded in a session: a hidden joint's confidence falls only with "
           "the view and the detection, not with what covers it.",
           "Angles are those of the fitted hand, bounded by its joint limits (e.g. MCP "
           "hyperextension at most 30 degrees): a joint beyond them reads at the limit.",
           WRIST["reason"][0].upper() + WRIST["reason"][1:] + "."]
    if scale_source != "user-hand-length":
        out.append("Scale: the model's average hand (no measured hand length given): lengths, "
                   "span and tremor and tapping amplitudes are relative.")
    if intrinsics_source != "file":
        out.append("Camera: default intrinsics (a 60 degree field of view assumed), not calibrated.")
    pinned = [k for k, share in at_limit_share.items() if share > 0.05]
    if pinned:
        out.append("More than 5 % of the frames at the fit's joint limit (the solver's bound, not a "
                   f"measurement; their confidence is cut to a quarter): {', '.join(pinned)}.")
    low = [k for k, r in rom.items() if r.get("low_confidence")]
    if low:
        out.append(f"Low confidence (fewer than 3 frames at confidence >= {LOW_CONFIDENCE}: seen "
                   f"edge-on or weakly detected): {', '.join(low)}.")
    return out


def measure_recording(model: HandModel, shape: HandShape, scale_source: str, intrinsics_source: str,
                      quats: np.ndarray, translations: np.ndarray, scores: np.ndarray,
                      times: np.ndarray, frames: np.ndarray,
                      stored: tuple[np.ndarray, np.ndarray] | None = None,
                      detected: Detected | None = None) -> Measured:
    """quats: (N, J, 4) local rotations, NaN rows where lost; translations: (N, 3) metres;
    scores: (N,) the detector's hand score, 0 where lost; times: (N,) s; frames: (N,) int.
    scale_source and intrinsics_source: the session header's. stored: the session's own
    angles and confidence ((N, 22) each, ANGLES' order, its /vrmi/angles channel), used in
    place of computing them; None: computed from the poses. detected: the detector's keypoints,
    for tremor (tremor_track); None: tremor from the fitted hand.

    1. Angles and their confidence per frame (angles.py).
    2. Range per angle, TAM per finger, opposition, span, composite flexion, dimensions,
       tremor, tapping.
    """
    art = build_articulation(model)
    if stored is None:
        c = am.hand_angles(model, art, shape, quats, translations, scores)
        hand, angles, conf, pinned = c.hand, c.degrees, c.confidence, c.pinned
    else:
        hand = am.pose_hand(model, shape, quats, translations)
        angles, conf = stored
        pinned = am.at_limit(angles, am.clinical_limits(art))
    rom = {s.name: active_rom(angles[:, k], conf[:, k], times, frames) | {"normal_deg": NORMAL_ROM[s.name]}
           for k, s in enumerate(am.ANGLES)}
    limit_share = {s.name: float(pinned[hand.tracked, k].mean()) if hand.tracked.any() else 0.0
                   for k, s in enumerate(am.ANGLES)}
    rest = model.rest(shape)
    dims = hand_dimensions(rest.keypoints, scale_source)
    kp = hand.keypoints
    measures = {
        "frames": {"total": len(times), "tracked": int(hand.tracked.sum())},
        "rom": rom, "rom_normal_source": ROM_SOURCE,
        "tam": _tam(rom), "tam_source": TAM_SOURCE,
        "opposition": opposition_score(times, frames, kp, dims["hand_length_mm"] / 1000),
        "span": finger_span(times, frames, kp, dims["relative"]),
        "composite_flexion": composite_flexion(times, frames, kp, dims["relative"]),
        "dimensions": dims,
        "tremor": _tremor(times, kp, hand.tracked, detected),
        "tapping": finger_tapping(times, np.linalg.norm(kp[:, 4] - kp[:, 8], axis=-1)),
        "wrist": WRIST,
        "low_confidence_share": {s.name: float((conf[hand.tracked, k] < LOW_CONFIDENCE).mean())
                                 if hand.tracked.any() else 1.0 for k, s in enumerate(am.ANGLES)},
        "at_limit_share": limit_share,
        "caveats": _caveats(scale_source, intrinsics_source, rom, limit_share),
    }
    return Measured(times, frames, angles, conf, kp, measures)
