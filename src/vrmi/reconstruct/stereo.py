"""Depth from a calibrated stereo pair or stereo video, by semi-global matching.

This is what the OAK-D computes on the device; here OpenCV's StereoSGBM does
it on the CPU. Frames come out in the rectified left camera: its intrinsics,
the rectified left image as colour, depth = f * baseline / disparity.

Calibration file (JSON, OpenCV conventions, lengths in metres):
{"width": W, "height": H, "K1": 3x3, "D1": [k1, k2, p1, p2, k3], "K2": 3x3,
 "D2": [...], "R": 3x3, "T": [tx, ty, tz]}  (R, T: right camera from left camera).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vrmi.errors import VrmiError
from vrmi.limits import MAX_INTRINSICS_FILE_BYTES, load_json
from vrmi.reconstruct.rgbd import RGBDFrame, make_frame
from vrmi.reconstruct.sources import iter_images
from vrmi.records import Intrinsics


@dataclass(frozen=True)
class StereoCalibration:
    size: tuple[int, int]  # (width, height) of each image
    K1: np.ndarray  # (3, 3) left camera matrix
    D1: np.ndarray  # (5,) left distortion
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray  # (3, 3) right_from_left rotation
    T: np.ndarray  # (3,) right_from_left translation, metres

    @staticmethod
    def load(path: str | Path) -> StereoCalibration:
        path = Path(path)
        try:
            d = load_json(path.read_bytes(), MAX_INTRINSICS_FILE_BYTES)
            return StereoCalibration(
                (int(d["width"]), int(d["height"])),
                np.asarray(d["K1"], float).reshape(3, 3), np.asarray(d.get("D1", [0] * 5), float).ravel(),
                np.asarray(d["K2"], float).reshape(3, 3), np.asarray(d.get("D2", [0] * 5), float).ravel(),
                np.asarray(d["R"], float).reshape(3, 3), np.asarray(d["T"], float).ravel())
        except FileNotFoundError:
            raise VrmiError(f"{path}: stereo calibration file not found") from None
        except (KeyError, ValueError, TypeError, AttributeError) as e:
            raise VrmiError(f"{path}: not a stereo calibration ({type(e).__name__}: {e}); "
                            "needs width, height, K1, K2, R, T") from None


@dataclass(frozen=True)
class SGBMParams:
    num_disparities: int = 128  # search range in pixels, multiple of 16
    block_size: int = 5
    uniqueness: int = 10
    speckle_window: int = 100
    speckle_range: int = 2
    min_disparity: int = 0


class StereoMatcher:
    """Rectifies a left/right pair and turns SGBM disparity into metric depth."""

    def __init__(self, calib: StereoCalibration, params: SGBMParams = SGBMParams()):
        w, h = calib.size
        R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(calib.K1, calib.D1, calib.K2, calib.D2, (w, h),
                                                    calib.R, calib.T, alpha=0)
        self.maps = (cv2.initUndistortRectifyMap(calib.K1, calib.D1, R1, P1, (w, h), cv2.CV_32FC1),
                     cv2.initUndistortRectifyMap(calib.K2, calib.D2, R2, P2, (w, h), cv2.CV_32FC1))
        self.focal = float(P1[0, 0])
        self.baseline = float(abs(P2[0, 3] / P2[0, 0]))  # P2[0, 3] = -f * baseline
        self.intrinsics = Intrinsics(P1[0, 0], P1[1, 1], P1[0, 2], P1[1, 2], w, h, "stereo-rectified")
        self.size = (w, h)
        c = 3 * params.block_size ** 2
        self.sgbm = cv2.StereoSGBM.create(
            minDisparity=params.min_disparity, numDisparities=params.num_disparities,
            blockSize=params.block_size, P1=8 * c, P2=32 * c, uniquenessRatio=params.uniqueness,
            speckleWindowSize=params.speckle_window, speckleRange=params.speckle_range,
            mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)

    def depth(self, left: np.ndarray, right: np.ndarray,
              what: str = "stereo pair") -> tuple[np.ndarray, np.ndarray]:
        """(depth (H, W) float32 m, rectified left (H, W, 3) uint8 RGB) from RGB or grey images."""
        for img, side in ((left, "left"), (right, "right")):
            if img.shape[1::-1] != self.size:
                raise VrmiError(f"{what}: {side} image is {img.shape[1]}x{img.shape[0]}, "
                                f"calibration is for {self.size[0]}x{self.size[1]}")
        rect = [cv2.remap(img, mx, my, cv2.INTER_LINEAR) for img, (mx, my) in zip((left, right), self.maps)]
        grey = [cv2.cvtColor(r, cv2.COLOR_RGB2GRAY) if r.ndim == 3 else r for r in rect]
        disp = self.sgbm.compute(grey[0], grey[1]).astype(np.float32) / 16.0  # SGBM: fixed point, 4 bits
        depth = np.where(disp > 0.5, self.focal * self.baseline / np.maximum(disp, 1e-6), 0.0)
        depth = depth.astype(np.float32)
        color = rect[0] if rect[0].ndim == 3 else np.repeat(rect[0][:, :, None], 3, axis=2)
        return depth, color


class StereoSource:
    """Frames from two image files, two folders of images, or two videos (left, right)."""

    def __init__(self, left: str | Path, right: str | Path, calib: StereoCalibration | str | Path,
                 params: SGBMParams = SGBMParams(), fps: float = 30.0):
        self.calib = calib if isinstance(calib, StereoCalibration) else StereoCalibration.load(calib)
        self.matcher = StereoMatcher(self.calib, params)
        self.intrinsics = self.matcher.intrinsics
        self.left, self.right = Path(left), Path(right)
        self.name = f"{self.left} + {self.right}"
        self.fps = fps

    def __iter__(self) -> Iterator[RGBDFrame]:
        for i, (left, right) in enumerate(zip(iter_images(self.left), iter_images(self.right))):
            depth, color = self.matcher.depth(left, right, f"{self.name} frame {i}")
            yield make_frame(i, i / self.fps, depth, 1.0, self.intrinsics, color, f"{self.name} frame {i}")

    def close(self) -> None:
        pass

