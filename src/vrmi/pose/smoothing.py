"""The One Euro filter (Casiez, Roussel and Vogel, CHI 2012) over arrays.

A low-pass filter whose cut-off rises with speed: still hands stop jittering,
fast ones are followed without lag. Every element of the array is filtered
on its own; irregular frame times are handled by using the true time step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class OneEuroSettings:
    min_cutoff: float = 1.0  # Hz: smoothing of a still hand (lower = smoother)
    beta: float = 0.5  # Hz per unit/s of speed (px/s, mm/s): higher = less lag
    d_cutoff: float = 1.0  # Hz: smoothing of the speed estimate


def _alpha(cutoff: np.ndarray | float, dt: float) -> np.ndarray | float:
    tau = 1.0 / (2 * np.pi * cutoff)
    return 1.0 / (1.0 + tau / dt)


class OneEuroFilter:
    """filter(t, x) -> smoothed x; reset() after the hand is lost."""

    def __init__(self, settings: OneEuroSettings = OneEuroSettings()):
        self.s = settings
        self.reset()

    def reset(self) -> None:
        self._t: float | None = None
        self._x: np.ndarray | None = None
        self._dx: np.ndarray | None = None

    def __call__(self, t: float, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if self._t is None or t <= self._t:
            self._t, self._x, self._dx = t, x.copy(), np.zeros_like(x)
            return x.copy()
        dt = t - self._t
        dx = (x - self._x) / dt
        self._dx = self._dx + _alpha(self.s.d_cutoff, dt) * (dx - self._dx)
        cutoff = self.s.min_cutoff + self.s.beta * np.abs(self._dx)
        self._x = self._x + _alpha(cutoff, dt) * (x - self._x)
        self._t = t
        return self._x.copy()
