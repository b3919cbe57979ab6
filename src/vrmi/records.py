"""The shared records every stage imports: a camera, a session's header (a hand's, or a mesh
recording's), one pose per frame, one frame's joint angles."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vrmi.limits import MAX_FOCAL_PX, MAX_IMAGE_SIDE


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera. source: "file" (given by the user) or "default-fov"."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    source: str = "file"

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def check(self) -> Intrinsics:
        """self, if it can be a camera; else ValueError with the cause (callers name the file)."""
        values = (self.fx, self.fy, self.cx, self.cy)
        if not all(math.isfinite(v) for v in values) or \
                not (0 < self.fx <= MAX_FOCAL_PX and 0 < self.fy <= MAX_FOCAL_PX) or \
                not (0 < self.width <= MAX_IMAGE_SIDE and 0 < self.height <= MAX_IMAGE_SIDE):
            raise ValueError(f"focal lengths must be positive (at most {MAX_FOCAL_PX:g} px) and "
                             f"sizes 1 to {MAX_IMAGE_SIDE} px (fx {self.fx:.6g}, fy "
                             f"{self.fy:.6g}, {self.width}x{self.height})")
        if not (0 <= self.cx <= self.width and 0 <= self.cy <= self.height):
            raise ValueError(f"principal point ({self.cx:.6g}, {self.cy:.6g}) outside the "
                             f"{self.width}x{self.height} image")
        return self


@dataclass(frozen=True)
class SessionHeader:
    """What holds for the whole recording."""

    hand_model: str  # "anny" or "mano"
    side: str  # "right" or "left"
    betas: np.ndarray  # (B,) shape coefficients
    scale: float  # uniform metric scale of the shape
    scale_source: str  # "user-hand-length" or "model-average"
    joint_names: tuple[str, ...]
    parents: np.ndarray  # (J,) int
    intrinsics: Intrinsics
    source_fps: float  # frame rate of the input, 0 if unknown (image folder)


@dataclass(frozen=True)
class MeshSessionHeader:
    """What holds for a recording of per-frame meshes (vrmi reconstruct): no hand model, no poses."""

    intrinsics: Intrinsics
    source_fps: float  # frame rate of the input, 0 if unknown


@dataclass(frozen=True)
class PoseFrame:
    """One input frame. When tracked is False the pose fields are None. filled: tracked but
    not seen (the hand lost or occluded there): the pose is the offline fit's motion prior
    between seen frames, confidence 0 and no keypoints2d."""

    index: int
    time_s: float  # capture time from the start of the recording
    tracked: bool
    confidence: float  # detector's hand score in [0, 1], 0 when lost
    quats: np.ndarray | None = None  # (J, 4) local joint rotations (x, y, z, w)
    translation: np.ndarray | None = None  # (3,) wrist position, camera space, metres
    keypoints2d: np.ndarray | None = None  # (21, 2) detected keypoints, pixels
    filled: bool = False


@dataclass(frozen=True)
class AngleFrame:
    """One frame's joint angles in the clinical convention (vrmi.measure.angles), as a session's
    /vrmi/angles channel and a live take hold them. When tracked is False degrees is None."""

    index: int  # the PoseFrame.index (a live take: the pose frame's sequence number)
    time_s: float  # its capture time
    names: tuple[str, ...]  # (A,) the angles, e.g. "index_pip_flexion"
    degrees: np.ndarray | None  # (A,) clinical degrees
    confidence: np.ndarray  # (A,) in [0, 1], 0 when lost

    @property
    def tracked(self) -> bool:
        return self.degrees is not None
