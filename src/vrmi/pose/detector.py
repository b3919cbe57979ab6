"""21 hand keypoints per frame with MediaPipe Hands (legacy solution, 0.10.21).

0.10.21 is the last release whose wheel carries the palm-detection and
landmark models; later ones download them at run time, which vrmi cannot.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass

import cv2
import numpy as np


@contextlib.contextmanager
def _quiet_native_stderr():
    """Silence what MediaPipe's C++ and TFLite print at start-up (absl and printf
    lines on fd 2 that no logging setting reaches), so errors stay readable."""
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def other_side(side: str) -> str:
    """"left" -> "right" and back."""
    return {"left": "right", "right": "left"}[side]


@dataclass(frozen=True)
class Detection:
    keypoints2d: np.ndarray  # (21, 2) pixels
    world: np.ndarray  # (21, 3) metres, hand-centred, camera-aligned axes
    side: str  # "right" or "left", for an unmirrored camera image
    score: float  # handedness confidence in [0, 1]


class HandDetector:
    """Wraps mediapipe.solutions.hands for one hand, or up to max_hands.

    video=True uses MediaPipe's tracking mode (landmarks seed the next frame's
    search), as a recording or a webcam stream should; False treats every
    image on its own. mirrored: the images are selfie-mirrored (MediaPipe's
    own assumption for its handedness label). In video mode, room for a second
    hand runs the palm search on every frame where fewer are tracked (pose/hands.py).
    """

    def __init__(self, video: bool = True, mirrored: bool = False,
                 min_detection_confidence: float = 0.5, min_tracking_confidence: float = 0.5,
                 max_hands: int = 1):
        with _quiet_native_stderr():
            import mediapipe as mp

            self._hands = mp.solutions.hands.Hands(
                static_image_mode=not video,
                max_num_hands=max_hands,
                model_complexity=1,
                min_detection_confidence=min_detection_confidence,
                min_tracking_confidence=min_tracking_confidence,
            )
        self._mirrored = mirrored
        self._started = False

    def detect(self, bgr: np.ndarray) -> Detection | None:
        """bgr: (H, W, 3) uint8 -> the most confident hand, or None."""
        hands = self.detect_hands(bgr)
        return hands[0] if hands else None

    def detect_hands(self, bgr: np.ndarray) -> list[Detection]:
        """bgr: (H, W, 3) uint8 -> up to max_hands hands, in MediaPipe's order (the first is
        the one detect() returns)."""
        h, w = bgr.shape[:2]
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        if self._started:
            result = self._hands.process(rgb)
        else:  # the inference delegates announce themselves on the first frame
            with _quiet_native_stderr():
                result = self._hands.process(rgb)
            self._started = True
        if not result.multi_hand_landmarks:
            return []
        return [self._detection(lm.landmark, wl.landmark, hd.classification[0], w, h)
                for lm, wl, hd in zip(result.multi_hand_landmarks,
                                      result.multi_hand_world_landmarks, result.multi_handedness)]

    def _detection(self, lm, wl, cls, w: int, h: int) -> Detection:
        # MediaPipe labels as if the image were mirrored; a plain camera sees the opposite hand.
        label = cls.label.lower()
        if not self._mirrored:
            label = other_side(label)
        return Detection(
            keypoints2d=np.array([[p.x * w, p.y * h] for p in lm]),
            world=np.array([[p.x, p.y, p.z] for p in wl]),
            side=label,
            score=float(cls.score),
        )

    def close(self) -> None:
        self._hands.close()

    def __enter__(self) -> HandDetector:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
