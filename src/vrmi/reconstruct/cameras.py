"""Live RGB-D cameras: Luxonis OAK-D (depthai) and Intel RealSense (pyrealsense2).

Both packages are optional and imported only when a camera is opened. Each
camera splits into the device loop (needs hardware) and a pure conversion of
its raw arrays to an RGBDFrame (`oakd_frame`, `realsense_frame`), which the
tests exercise with recorded frames from the same kinds of sensor.
Device code follows the depthai 2.x and pyrealsense2 2.5x APIs.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np

from vrmi.errors import VrmiError
from vrmi.reconstruct.rgbd import RGBDFrame, make_frame
from vrmi.records import Intrinsics


def oakd_frame(index: int, time_s: float, depth_mm: np.ndarray, bgr: np.ndarray | None,
               K: np.ndarray) -> RGBDFrame:
    """OAK-D output -> frame. depth_mm: (H, W) uint16 aligned to the colour camera (mm);
    bgr: (H, W, 3) uint8 as depthai delivers it, or None; K: (3, 3) colour intrinsics."""
    h, w = depth_mm.shape
    intr = Intrinsics(float(K[0][0]), float(K[1][1]), float(K[0][2]), float(K[1][2]), w, h, "device")
    rgb = None if bgr is None else np.ascontiguousarray(bgr[:, :, ::-1])
    return make_frame(index, time_s, depth_mm, 0.001, intr, rgb, f"oakd frame {index}")


def realsense_frame(index: int, time_s: float, depth: np.ndarray, depth_scale: float,
                    rgb: np.ndarray | None, fx: float, fy: float, ppx: float, ppy: float) -> RGBDFrame:
    """RealSense output -> frame. depth: (H, W) uint16 aligned to colour; depth_scale:
    the sensor's metres per count (0.001 for D4xx, 0.000125 for SR30x); rgb: (H, W, 3) or None."""
    h, w = depth.shape
    intr = Intrinsics(float(fx), float(fy), float(ppx), float(ppy), w, h, "device")
    return make_frame(index, time_s, depth, float(depth_scale), intr, rgb, f"realsense frame {index}")


class OakDCamera:
    """A live OAK-D: on-device stereo depth aligned to the colour camera."""

    name = "oakd"
    fps = 30.0

    def __init__(self, width: int = 640, height: int = 400, max_frames: int | None = None):
        try:
            import depthai as dai
        except ImportError:
            raise VrmiError("oakd: the depthai package is not installed (pip install depthai)") from None
        if not dai.Device.getAllAvailableDevices():
            raise VrmiError("oakd: no camera connected (depthai found no device)")
        self._dai = dai
        self.size = (width, height)
        self.max_frames = max_frames
        self.intrinsics: Intrinsics | None = None

    def __iter__(self) -> Iterator[RGBDFrame]:
        dai = self._dai
        w, h = self.size
        p = dai.Pipeline()
        cam = p.create(dai.node.ColorCamera)
        cam.setPreviewSize(w, h)
        cam.setInterleaved(False)
        left, right = p.create(dai.node.MonoCamera), p.create(dai.node.MonoCamera)
        left.setBoardSocket(dai.CameraBoardSocket.CAM_B)
        right.setBoardSocket(dai.CameraBoardSocket.CAM_C)
        stereo = p.create(dai.node.StereoDepth)
        stereo.setDefaultProfilePreset(dai.node.StereoDepth.PresetMode.HIGH_DENSITY)
        stereo.setDepthAlign(dai.CameraBoardSocket.CAM_A)
        stereo.setOutputSize(w, h)
        left.out.link(stereo.left)
        right.out.link(stereo.right)
        outs = {}
        for name, src in (("rgb", cam.preview), ("depth", stereo.depth)):
            x = p.create(dai.node.XLinkOut)
            x.setStreamName(name)
            src.link(x.input)
            outs[name] = x
        try:
            device = dai.Device(p)
        except RuntimeError as e:
            raise VrmiError(f"oakd: cannot start the camera ({e})") from None
        with device:
            K = np.asarray(device.readCalibration().getCameraIntrinsics(dai.CameraBoardSocket.CAM_A, w, h))
            q_rgb = device.getOutputQueue("rgb", maxSize=4, blocking=False)
            q_depth = device.getOutputQueue("depth", maxSize=4, blocking=False)
            t0 = time.monotonic()
            i = 0
            while self.max_frames is None or i < self.max_frames:
                depth = q_depth.get().getFrame()
                bgr = q_rgb.get().getCvFrame()
                frame = oakd_frame(i, time.monotonic() - t0, depth, bgr, K)
                self.intrinsics = frame.intrinsics
                yield frame
                i += 1

    def close(self) -> None:
        pass


class RealSenseCamera:
    """A live RealSense: depth aligned to colour by the SDK."""

    name = "realsense"
    fps = 30.0

    def __init__(self, width: int = 640, height: int = 480, max_frames: int | None = None):
        try:
            import pyrealsense2 as rs
        except ImportError:
            raise VrmiError("realsense: the pyrealsense2 package is not installed "
                            "(pip install pyrealsense2)") from None
        if len(rs.context().query_devices()) == 0:
            raise VrmiError("realsense: no camera connected (librealsense found no device)")
        self._rs = rs
        self.size = (width, height)
        self.max_frames = max_frames
        self.intrinsics: Intrinsics | None = None

    def __iter__(self) -> Iterator[RGBDFrame]:
        rs = self._rs
        w, h = self.size
        pipe, cfg = rs.pipeline(), rs.config()
        cfg.enable_stream(rs.stream.depth, w, h, rs.format.z16, 30)
        cfg.enable_stream(rs.stream.color, w, h, rs.format.rgb8, 30)
        try:
            profile = pipe.start(cfg)
        except RuntimeError as e:
            raise VrmiError(f"realsense: cannot start the camera ({e})") from None
        try:
            scale = profile.get_device().first_depth_sensor().get_depth_scale()
            align = rs.align(rs.stream.color)
            t0 = time.monotonic()
            i = 0
            while self.max_frames is None or i < self.max_frames:
                fs = align.process(pipe.wait_for_frames())
                d, c = fs.get_depth_frame(), fs.get_color_frame()
                if not d or not c:
                    continue
                k = c.profile.as_video_stream_profile().intrinsics
                frame = realsense_frame(i, time.monotonic() - t0, np.asanyarray(d.get_data()), scale,
                                        np.asanyarray(c.get_data()), k.fx, k.fy, k.ppx, k.ppy)
                self.intrinsics = frame.intrinsics
                yield frame
                i += 1
        finally:
            pipe.stop()

    def close(self) -> None:
        pass


def open_camera(kind: str, max_frames: int | None = None) -> OakDCamera | RealSenseCamera:
    """"oakd" or "realsense" -> a live source; VrmiError if the package or camera is missing."""
    if kind == "oakd":
        return OakDCamera(max_frames=max_frames)
    if kind == "realsense":
        return RealSenseCamera(max_frames=max_frames)
    raise VrmiError(f"camera {kind!r}: unknown; use oakd or realsense")
