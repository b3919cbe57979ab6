"""Finger tapping: thumb tip to index tip, opened and closed as fast and as wide as possible,
the way movement-disorder clinics score it (taps, rate, amplitude, and their decrement)."""

from __future__ import annotations

import numpy as np
from scipy.signal import find_peaks, savgol_filter

from vrmi.measure.motion import not_enough
from vrmi.measure.signals import evenly_sampled

MIN_TAPS = 3
MAX_RATE_HZ = 8.0  # faster than anyone taps: closings nearer than this are one
PROMINENCE = 0.3  # of the distance's 5-95 % spread: smaller dips are not taps
# The fit's fingertips jitter from frame to frame; a quadratic Savitzky-Golay fit over this
# long a window (5 frames at 30 Hz) calms it and keeps a 4 Hz cycle's extremes within 4 %.
SMOOTH_S = 0.17


def _trend(values: np.ndarray) -> tuple[float, float]:
    """(slope per tap, change from the first tap to the last as a share of the first) of a
    straight line fitted through values (K,)."""
    slope, first = np.polyfit(np.arange(len(values)), values, 1)
    return float(slope), float(slope * (len(values) - 1) / first) if first else 0.0


def finger_tapping(times: np.ndarray, distance: np.ndarray) -> dict:
    """times: (N,) seconds; distance: (N,) thumb tip to index tip, metres, NaN where lost.

    1. The longest tracked stretch, evenly resampled, smoothed over SMOOTH_S.
    2. Closings: the distance's minima that stand out by PROMINENCE of its spread.
    3. Each tap (closing to closing): its amplitude, the widest opening less the closing
       before it, and its rate, 1 / the time between the closings.
    4. The decrement: a line through amplitudes and rates over the taps, as the change from
       the first tap to the last (negative: a decrement).
    """
    t, d, rate = evenly_sampled(times, distance[:, None])
    if len(t) < 4:
        return not_enough("too few tracked frames")
    window = max(int(SMOOTH_S * rate) // 2 * 2 + 1, 3)
    d = savgol_filter(d[:, 0], window, 2) if len(d) > window else d[:, 0]
    spread = float(np.percentile(d, 95) - np.percentile(d, 5))
    closings, _ = find_peaks(-d, prominence=max(PROMINENCE * spread, 1e-6),
                             distance=max(int(rate / MAX_RATE_HZ), 1))
    if len(closings) < MIN_TAPS + 1:
        return not_enough(f"{max(len(closings) - 1, 0)} thumb-index taps, at least {MIN_TAPS} needed")
    amplitude = np.array([d[a:b].max() - d[a] for a, b in zip(closings[:-1], closings[1:])])
    rates = 1.0 / np.diff(t[closings])
    amp_slope, amp_change = _trend(amplitude)
    rate_slope, rate_change = _trend(rates)
    return {
        "status": "ok", "taps": len(amplitude),
        "rate_hz": float(len(amplitude) / (t[closings[-1]] - t[closings[0]])),
        "amplitude_mm": 1000 * float(amplitude.mean()),
        "amplitude_mm_per_tap": (1000 * amplitude).tolist(), "rate_hz_per_tap": rates.tolist(),
        "closing_times_s": t[closings].tolist(),
        "amplitude_decrement": {"slope_mm_per_tap": 1000 * amp_slope, "change_first_to_last": amp_change},
        "rate_decrement": {"slope_hz_per_tap": rate_slope, "change_first_to_last": rate_change},
    }
