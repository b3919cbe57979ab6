"""The RGB-D job: an input (recorded, stereo, monocular or a live camera) -> per-frame meshes
in a mesh-only session, the hand found in the colour frames first unless told not to."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from vrmi.capture import load_intrinsics
from vrmi.errors import VrmiError
from vrmi.reconstruct import ReconstructParams, Report, reconstruct
from vrmi.reconstruct.handmask import MaskedSource

CAMERAS = ("oakd", "realsense")


@dataclass(frozen=True)
class RGBDInput:
    """Where the depth comes from. spec: a recording (folder or depth image), a left image,
    folder or video (with right and stereo_calib), colour frames (with onnx), or a camera
    name in CAMERAS."""

    spec: str
    intrinsics: str | None = None  # camera file; else the recording's own
    layout: str = "auto"  # "tum", "redwood", "folder" or "auto"
    depth_unit: str | None = None
    fps: float = 30.0  # for inputs without timestamps
    color: str | None = None  # colour image for a single depth image
    masks: str | None = None  # folder of hand masks, one per frame
    frames: int | None = None  # stop after this many
    right: str | None = None
    stereo_calib: str | None = None
    onnx: str | None = None  # a monocular depth model
    onnx_output: str = "depth"  # or "inverse"
    onnx_scale: float = 1.0  # model output -> metres


def open_rgbd(inp: RGBDInput):
    """The frame source for inp; VrmiError naming the input for bad input."""
    intr = load_intrinsics(inp.intrinsics) if inp.intrinsics else None
    if inp.spec in CAMERAS:
        from vrmi.reconstruct.cameras import open_camera

        return open_camera(inp.spec, inp.frames)
    if inp.right or inp.stereo_calib:
        if not (inp.right and inp.stereo_calib):
            raise VrmiError(f"{inp.spec}: stereo needs both --right and --stereo-calib")
        from vrmi.reconstruct.stereo import StereoSource

        return StereoSource(inp.spec, inp.right, inp.stereo_calib, fps=inp.fps)
    if inp.onnx:
        from vrmi.reconstruct.monocular import MonocularDepth, MonocularParams, MonocularSource

        model = MonocularDepth(inp.onnx, MonocularParams(output=inp.onnx_output, scale=inp.onnx_scale))
        return MonocularSource(inp.spec, model, intr, fps=inp.fps)
    from vrmi.reconstruct.sources import open_recording

    return open_recording(inp.spec, inp.layout, intr, inp.depth_unit, inp.fps, inp.color, inp.masks)


def reconstruct_rgbd(inp: RGBDInput, output: str | Path, params: ReconstructParams,
                     hand_mask: bool = True, views: bool = False) -> Report:
    """Meshes of inp's frames (views: one mesh of all frames merged) into a session at output,
    written whole or not at all; hand_mask: the hand found in the colour frames (MediaPipe and
    the fitted model's silhouette) before the background is removed by depth."""
    source = open_rgbd(inp)
    if hand_mask:
        source = MaskedSource(source)
    return reconstruct(source, output, params, max_frames=inp.frames, views=views)
