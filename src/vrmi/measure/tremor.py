"""Tremor per fingertip: the dominant frequency and amplitude of its motion in 3-12 Hz.

Why these limits: physiological, essential and parkinsonian tremors lie between about 3 and
12 Hz. Seeing 12 Hz needs a frame rate of at least twice that (MIN_RATE_HZ, Nyquist). The
Welch spectrum averages SEGMENT_S-long segments (a 0.5 Hz bin; the peak's frequency is then
placed between bins by the power-weighted centre of its main lobe, well inside 0.3 Hz for
a steady tremor), and an average needs at least three half-overlapping segments: MIN_SECONDS
of one unbroken stretch. Below either the measure is "not measurable".
"""

from __future__ import annotations

import numpy as np
from scipy.signal import welch

from vrmi.measure.signals import evenly_sampled

BAND_HZ = (3.0, 12.0)
MIN_RATE_HZ = 2 * BAND_HZ[1]
SEGMENT_S = 2.0
MIN_SECONDS = 2 * SEGMENT_S  # three segments overlapping by half
_LOBE = 2  # a Hann window's main lobe spans +-2 bins


def not_measurable(reason: str) -> dict:
    return {"status": "not measurable", "reason": reason}


def tremor(times: np.ndarray, positions: np.ndarray) -> dict:
    """times: (N,) seconds; positions: (N, C) one fingertip, metres (C axes: 3 in space, 2
    across the image), NaN where lost.

    1. The longest tracked stretch, evenly resampled (signals.evenly_sampled).
    2. Welch's power spectral density per axis (linear detrend per segment, which removes
       the slow voluntary motion), summed over the axes.
    3. The highest bin in the band; its frequency the power-weighted centre of its main
       lobe, its amplitude that of the sinusoid with the lobe's power: sqrt(2 P).
    """
    t, x, rate = evenly_sampled(times, positions)
    if rate < MIN_RATE_HZ:
        return not_measurable(f"frame rate {rate:.1f} Hz, at least {MIN_RATE_HZ:.0f} Hz needed "
                              f"to see {BAND_HZ[1]:.0f} Hz")
    duration = float(t[-1] - t[0])
    if duration < MIN_SECONDS:
        return not_measurable(f"{duration:.2f} s of unbroken tracking, at least {MIN_SECONDS:.0f} s needed")
    n = int(round(SEGMENT_S * rate))
    freqs, psd = welch(x, fs=rate, nperseg=n, noverlap=n // 2, detrend="linear", axis=0)
    power = psd.sum(axis=1)
    df = float(freqs[1] - freqs[0])
    band = np.flatnonzero((freqs >= BAND_HZ[0]) & (freqs <= BAND_HZ[1]))
    k = int(band[np.argmax(power[band])])
    lobe = slice(max(k - _LOBE, 0), k + _LOBE + 1)
    lobe_power = float(power[lobe].sum() * df)
    band_power = float(power[band].sum() * df)
    return {
        "status": "ok",
        "frequency_hz": float((freqs[lobe] * power[lobe]).sum() / power[lobe].sum()),
        "amplitude_mm": 1000 * float(np.sqrt(2 * lobe_power)),
        "peak_share_of_band": lobe_power / band_power if band_power > 0 else 0.0,
        "seconds_used": duration,
        "spectrum": {"frequency_hz": freqs[band].tolist(), "power_mm2_per_hz": (1e6 * power[band]).tolist()},
    }
