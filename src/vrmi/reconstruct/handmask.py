"""Hand masks for RGB-D frames from the pose pipeline.

Background removal by depth alone keeps whatever lies near the hand (a sleeve,
the table it rests on). When a frame has colour, MediaPipe finds the hand, the
hand model is fitted to it, and its ray-cast silhouette, grown by a margin for
the fit's error, becomes the frame's mask (RGBDFrame.mask). Frames where no
hand is found keep no mask, and foreground_mask falls back to the depth range.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Iterator
from typing import TYPE_CHECKING

import cv2
import numpy as np

from vrmi.reconstruct.rgbd import RGBDFrame

if TYPE_CHECKING:
    from vrmi.pose.tracking import FrameTracker
    from vrmi.render import RayCaster


class HandMasker:
    """Call with an RGBDFrame -> (H, W) bool mask, or None when no hand is seen."""

    def __init__(self, margin_px: int = 8):
        from vrmi.pose.detector import HandDetector

        self._detector = HandDetector(video=True)
        self._margin = margin_px
        self._trackers: dict = {}

    def _tracker(self, side: str, frame: RGBDFrame) -> tuple[FrameTracker, RayCaster]:
        key = (side, frame.intrinsics)
        if key not in self._trackers:
            from vrmi.hand import load_hand_model
            from vrmi.pose.fit import make_fitter
            from vrmi.pose.tracking import FrameTracker
            from vrmi.render import RayCaster

            model = load_hand_model(side)
            # The silhouette does not depend on the metric scale: a larger hand
            # further away projects the same, so the average hand serves.
            fitter = make_fitter(model, frame.intrinsics.K)
            caster = RayCaster(frame.intrinsics.K, frame.depth.shape[1], frame.depth.shape[0])
            # Unsmoothed: a mask must follow this frame, not a filtered past.
            self._trackers[key] = (FrameTracker(fitter, None), caster)
        return self._trackers[key]

    def __call__(self, frame: RGBDFrame) -> np.ndarray | None:
        if frame.color is None:
            return None
        d = self._detector.detect(cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR))
        if d is None:
            for tracker, _ in self._trackers.values():
                tracker.lost()
            return None
        tracker, caster = self._tracker(d.side, frame)
        p = tracker.step(d, frame.time_s)
        fitter = tracker.fitter
        verts, _ = fitter.model.pose(fitter.rest, fitter.art.quats(p), p[3:6])
        mask = caster.cast(verts, fitter.model.faces).mask.astype(np.uint8)
        size = 2 * self._margin + 1
        return cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))) > 0

    def close(self) -> None:
        self._detector.close()


class MaskedSource:
    """A frame source whose colour frames gain hand masks (frames with a mask keep theirs)."""

    def __init__(self, source: Iterable[RGBDFrame]):
        self._source = source
        self.name = getattr(source, "name", "")
        self.fps = getattr(source, "fps", 0.0)

    def close(self) -> None:
        close = getattr(self._source, "close", None)
        if close:
            close()

    def __iter__(self) -> Iterator[RGBDFrame]:
        masker = HandMasker()
        try:
            for frame in self._source:
                if frame.mask is None and frame.color is not None:
                    frame = dataclasses.replace(frame, mask=masker(frame))
                yield frame
        finally:
            masker.close()
