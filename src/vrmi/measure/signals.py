"""A recording's per-frame signal as an evenly sampled one: the longest stretch of tracked
frames, short gaps bridged, resampled at the recording's own rate."""

from __future__ import annotations

import numpy as np

MAX_GAP_FRAMES = 3  # a lost stretch this short is bridged by interpolation; longer ones split


def longest_run(valid: np.ndarray, max_gap: int = MAX_GAP_FRAMES) -> tuple[int, int]:
    """valid: (N,) bool -> [start, stop) of the longest stretch that starts and ends valid and
    has no gap longer than max_gap frames; (0, 0) when no frame is valid."""
    idx = np.flatnonzero(valid)
    if len(idx) == 0:
        return 0, 0
    breaks = np.flatnonzero(np.diff(idx) > max_gap + 1)
    starts = np.concatenate([[0], breaks + 1])
    stops = np.concatenate([breaks, [len(idx) - 1]])
    k = int(np.argmax(idx[stops] - idx[starts]))
    return int(idx[starts[k]]), int(idx[stops[k]]) + 1


def evenly_sampled(times: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """The longest bridged stretch of values, resampled evenly.

    times: (N,) seconds, increasing; values: (N, C), NaN rows where lost ->
    (times (M,), values (M, C), rate in Hz); rate 0 when fewer than 2 frames.
    """
    start, stop = longest_run(np.isfinite(values).all(axis=1))
    t, v = times[start:stop], values[start:stop]
    if stop - start < 2:
        return t, v, 0.0
    ok = np.isfinite(v).all(axis=1)
    rate = 1.0 / float(np.median(np.diff(t[ok])))
    grid = t[0] + np.arange(int(np.floor((t[-1] - t[0]) * rate + 1e-6)) + 1) / rate
    out = np.stack([np.interp(grid, t[ok], v[ok, c]) for c in range(v.shape[1])], axis=1)
    return grid, out, rate
