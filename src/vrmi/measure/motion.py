"""Active range of motion per joint and total active motion per finger, from per-frame angles.

Only values seen with confidence count: a joint's extremes are taken over its frames with
confidence >= LOW_CONFIDENCE; where fewer than MIN_FRAMES frames are that confident, over
every tracked frame, and the result says it is low confidence rather than mixing them in
silently.
"""

from __future__ import annotations

import numpy as np

from vrmi.measure.normals import TAM_NORMAL_DEG, tam_grade

LOW_CONFIDENCE = 0.3  # below it a value is shown as low confidence
MIN_FRAMES = 3  # the fewest frames a range is read from


def not_enough(reason: str) -> dict:
    """What a measure says when the recording cannot give it."""
    return {"status": "not enough data", "reason": reason}


def active_rom(angle: np.ndarray, confidence: np.ndarray, times: np.ndarray, frames: np.ndarray) -> dict:
    """One joint's range. angle: (N,) degrees, NaN where lost; confidence: (N,) in [0, 1];
    times: (N,) seconds; frames: (N,) input frame numbers.

    1. The frames to read: the confident ones, else (flagged) every tracked one.
    2. The minimum and maximum there, with the frame and time each was reached.
    """
    tracked = np.isfinite(angle)
    seen = tracked & (confidence >= LOW_CONFIDENCE)
    low = seen.sum() < MIN_FRAMES
    use = tracked if low else seen
    if use.sum() < MIN_FRAMES:
        return not_enough(f"{int(tracked.sum())} tracked frames, at least {MIN_FRAMES} needed")
    idx = np.flatnonzero(use)
    lo, hi = idx[np.argmin(angle[idx])], idx[np.argmax(angle[idx])]
    return {
        "status": "ok", "min_deg": float(angle[lo]), "max_deg": float(angle[hi]),
        "arc_deg": float(angle[hi] - angle[lo]),
        "min_frame": int(frames[lo]), "min_time_s": float(times[lo]), "min_confidence": float(confidence[lo]),
        "max_frame": int(frames[hi]), "max_time_s": float(times[hi]), "max_confidence": float(confidence[hi]),
        "frames_used": int(use.sum()), "low_confidence": bool(low),
    }


def total_active_motion(roms: list[dict], graded: bool = True) -> dict:
    """TAM of one finger from its flexion joints' ranges (MCP, PIP, DIP; the thumb's MCP, IP).

    TAM = sum of the maximum flexions - sum of the extension deficits (a joint that never
    reached 0 lacks its minimum; hyperextension adds nothing, as ASSH counts it).
    """
    missing = [i for i, r in enumerate(roms) if r.get("status") != "ok"]
    if missing:
        return not_enough("a joint of the finger has no range")
    flexion = sum(max(r["max_deg"], 0.0) for r in roms)
    deficit = sum(max(r["min_deg"], 0.0) for r in roms)
    tam = flexion - deficit
    out = {"status": "ok", "tam_deg": float(tam), "flexion_sum_deg": float(flexion),
           "extension_deficit_sum_deg": float(deficit),
           "low_confidence": any(r["low_confidence"] for r in roms)}
    if graded:
        out |= {"percent_of_normal": float(100 * tam / TAM_NORMAL_DEG), "grade": tam_grade(tam)}
    return out
