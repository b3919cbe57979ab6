"""Depth from a single colour image with a user-supplied ONNX model (e.g. GLPN).

vrmi ships no weights: the user exports a model (the original system used
GLPN, which predicts metric depth) to ONNX and passes the file. Contract:
one float32 input (1, 3, H, W) of RGB scaled to [0, 1] then normalised by
mean/std; one output (1, H', W') or (1, 1, H', W') of depth (or inverse
depth). Fixed input sizes are honoured by resizing; the output is resized back
to the image and multiplied by `scale` to give metres.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vrmi.errors import VrmiError
from vrmi.reconstruct.rgbd import RGBDFrame, make_frame
from vrmi.reconstruct.sources import iter_images
from vrmi.records import Intrinsics


@dataclass(frozen=True)
class MonocularParams:
    mean: tuple[float, float, float] = (0.485, 0.456, 0.406)  # ImageNet, as GLPN's processor
    std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    output: str = "depth"  # "depth" or "inverse" (relative models such as MiDaS)
    scale: float = 1.0  # model units -> metres (after inversion for "inverse")
    size: tuple[int, int] | None = None  # (width, height) to feed a model with dynamic input; None: native


class MonocularDepth:
    """An ONNX depth model run with onnxruntime on the CPU."""

    def __init__(self, model_path: str | Path, params: MonocularParams = MonocularParams()):
        self.path = Path(model_path)
        if not self.path.is_file():
            raise VrmiError(f"{self.path}: ONNX model file not found")
        if params.output not in ("depth", "inverse"):
            raise VrmiError(f"{self.path}: output must be 'depth' or 'inverse', not {params.output!r}")
        try:
            import onnxruntime as ort
        except ImportError:
            raise VrmiError(f"{self.path}: monocular depth needs onnxruntime "
                            f"(pip install onnxruntime)") from None
        try:
            self.session = ort.InferenceSession(str(self.path), providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types for bad files
            raise VrmiError(f"{self.path}: not a loadable ONNX model ({type(e).__name__}: {e})") from None
        inputs = self.session.get_inputs()
        if len(inputs) != 1 or len(inputs[0].shape) != 4:
            raise VrmiError(f"{self.path}: expected one (1, 3, H, W) input, got "
                            f"{[(i.name, i.shape) for i in inputs]}")
        self.input_name = inputs[0].name
        h, w = inputs[0].shape[2:]
        self.fixed = (w, h) if isinstance(w, int) and isinstance(h, int) else None
        self.params = params

    def predict(self, rgb: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB -> (H, W) float32 depth in metres (0 where not positive)."""
        h, w = rgb.shape[:2]
        size = self.fixed or self.params.size
        x = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA) if size and size != (w, h) else rgb
        mean, std = (np.asarray(v, dtype=np.float32) for v in (self.params.mean, self.params.std))
        x = (x.astype(np.float32) / 255.0 - mean) / std
        x = np.ascontiguousarray(x.transpose(2, 0, 1)[None])
        out: np.ndarray = np.squeeze(np.asarray(self.session.run(None, {self.input_name: x})[0],
                                                dtype=np.float32))
        if out.ndim != 2:
            raise VrmiError(f"{self.path}: output must be (1, H, W) or (1, 1, H, W), got {out.shape}")
        if out.shape != (h, w):
            out = cv2.resize(out, (w, h), interpolation=cv2.INTER_LINEAR)
        if self.params.output == "inverse":
            out = np.where(out > 0, 1.0 / np.maximum(out, 1e-9), 0.0)
        return np.where(out > 0, out * self.params.scale, 0.0).astype(np.float32)


class MonocularSource:
    """RGBDFrames from colour images (file, folder or video) through a depth model."""

    def __init__(self, images: str | Path, model: MonocularDepth, intrinsics: Intrinsics | None,
                 fps: float = 30.0):
        self.images = Path(images)
        self.model = model
        self.intrinsics = intrinsics
        self.name = str(self.images)
        self.fps = fps

    def __iter__(self) -> Iterator[RGBDFrame]:
        for i, rgb in enumerate(iter_images(self.images)):
            depth = self.model.predict(rgb)
            yield make_frame(i, i / self.fps, depth, 1.0, self.intrinsics, rgb, f"{self.name} frame {i}")

    def close(self) -> None:
        pass
