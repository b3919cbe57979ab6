"""Frame-to-frame fitting: One Euro smoothing of the detections, warm starts, resets on loss.

Shared by the offline pipeline, the live uplink and the RGB-D hand masks, so
that all three follow a hand the same way.
"""

from __future__ import annotations

import numpy as np

from vrmi.pose.detector import Detection
from vrmi.pose.fit import PoseFitter
from vrmi.pose.smoothing import OneEuroFilter, OneEuroSettings


class FrameTracker:
    """step(detection, t) -> params (P,) of each tracked frame; lost() when there is none."""

    def __init__(self, fitter: PoseFitter, smoothing: OneEuroSettings | None = OneEuroSettings()):
        self.fitter = fitter
        self._smooth = (OneEuroFilter(smoothing), OneEuroFilter(smoothing)) if smoothing else None
        self._prev: np.ndarray | None = None

    def step(self, d: Detection, t: float) -> np.ndarray:
        kp2d, world = d.keypoints2d, d.world
        if self._smooth:
            kp2d = self._smooth[0](t, kp2d)
            world = self._smooth[1](t, world * 1000) / 1000  # mm, so one beta suits both
        self._prev = self.fitter.fit(kp2d, world, init=self._prev)
        return self._prev

    def lost(self) -> None:
        """The hand is gone: the next frame starts cold and unsmoothed."""
        self._prev = None
        for f in self._smooth or ():
            f.reset()

    def restart(self) -> None:
        """The skeleton changed (a new shape): the last pose is no start for it."""
        self._prev = None
