"""The reconstruction pipeline: one RGB-D frame (or several views) -> one compressed mesh.

    frame -> foreground mask -> realtime:  organised mesh of the depth image
                             -> poisson / ball-pivoting:  cloud (voxel, outliers,
                                normals) -> [registration of views] -> surface
          -> Draco bytes

Entry points: reconstruct_frame (one frame), reconstruct_views (several views
of one hand merged into one mesh), reconstruct (a whole source into a session).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from vrmi.errors import VrmiError
from vrmi.reconstruct.codec import CodecParams, encode_mesh
from vrmi.reconstruct.geometry import Mesh
from vrmi.reconstruct.pointcloud import CloudParams, foreground_mask, frame_cloud
from vrmi.reconstruct.realtime import RealtimeParams, organised_mesh
from vrmi.reconstruct.registration import RegistrationParams, merge_views
from vrmi.reconstruct.rgbd import EmptyFrameError, RGBDFrame
from vrmi.reconstruct.surface import BallPivotingParams, PoissonParams, ball_pivoting, poisson

METHODS = ("realtime", "poisson", "ball-pivoting")


@dataclass(frozen=True)
class ReconstructParams:
    method: str = "realtime"  # one of METHODS
    cloud: CloudParams = field(default_factory=CloudParams)
    realtime: RealtimeParams = field(default_factory=RealtimeParams)
    poisson: PoissonParams = field(default_factory=PoissonParams)
    ball_pivoting: BallPivotingParams = field(default_factory=BallPivotingParams)
    registration: RegistrationParams = field(default_factory=RegistrationParams)
    codec: CodecParams = field(default_factory=CodecParams)

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise VrmiError(f"method {self.method!r}: unknown; use one of {', '.join(METHODS)}")


@dataclass(frozen=True)
class FrameResult:
    index: int
    time_s: float
    mesh: Mesh
    data: bytes  # the Draco-encoded mesh
    seconds: float  # wall time from depth image to Draco bytes
    points: int  # foreground points (realtime: grid vertices) the surface was built from


def mesh_frame(frame: RGBDFrame, params: ReconstructParams = ReconstructParams()) -> tuple[Mesh, int]:
    """(mesh, points used) for one frame, by params.method. Raises VrmiError for empty frames."""
    what = frame.name or f"frame {frame.index}"
    if params.method == "realtime":
        mask = foreground_mask(frame, params.cloud)
        mesh = organised_mesh(frame, mask, params.realtime)
        if mesh.num_faces == 0:
            raise EmptyFrameError(f"{what}: all background (no surface left to mesh)")
        return mesh, mesh.num_vertices
    cloud = frame_cloud(frame, params.cloud)
    if params.method == "poisson":
        return poisson(cloud, params.poisson, what), len(cloud)
    return ball_pivoting(cloud, params.ball_pivoting, what), len(cloud)


def reconstruct_frame(frame: RGBDFrame, params: ReconstructParams = ReconstructParams()) -> FrameResult:
    """One frame -> mesh and its Draco bytes, timed end to end."""
    t0 = time.perf_counter()
    mesh, points = mesh_frame(frame, params)
    data = encode_mesh(mesh, params.codec)
    return FrameResult(frame.index, frame.time_s, mesh, data, time.perf_counter() - t0, points)


def reconstruct_views(frames: list[RGBDFrame], inits: list[np.ndarray | None] | None = None,
                      params: ReconstructParams = ReconstructParams()) -> FrameResult:
    """Several views of one hand (e.g. turning from palm to back) -> one mesh in frames[0]'s camera.

    inits[i]: rough (4, 4) camera0_from_camera_i, e.g. from the pose pipeline; None
    chains the previous view's result (small motion between consecutive frames).
    Consecutive views should differ by <= ~45 degrees: the palm and the back
    of a hand share only its edge, too little for ICP to lock onto directly.
    The surface is Poisson or ball pivoting (realtime falls back to Poisson).
    """
    if not frames:
        raise VrmiError("views: no frames to merge")
    t0 = time.perf_counter()
    clouds = [frame_cloud(f, params.cloud) for f in frames]
    given = inits or [None] * len(frames)
    merged = clouds[0]
    prev = np.eye(4)
    regs_all = []
    # merge_views registers in order; feed it the chained guesses one view at a time.
    for i in range(1, len(clouds)):
        init = given[i] if given[i] is not None else prev
        merged, regs = merge_views([merged, clouds[i]], [None, init], params.registration,
                                   voxel_m=params.cloud.voxel_m)
        prev = regs[1].transform
        regs_all.append(regs[1])
    what = f"{len(frames)} views from {frames[0].name or 'frame 0'}"
    mesh = (ball_pivoting(merged, params.ball_pivoting, what) if params.method == "ball-pivoting"
            else poisson(merged, params.poisson, what))
    data = encode_mesh(mesh, params.codec)
    return FrameResult(frames[0].index, frames[0].time_s, mesh, data, time.perf_counter() - t0, len(merged))


@dataclass
class Report:
    """What `vrmi reconstruct` did, for the terminal and the session summary."""

    input: str
    output: str
    method: str
    frames: int = 0  # frames read
    meshed: int = 0  # frames that gave a mesh
    skipped: list[tuple[int, str]] = field(default_factory=list)  # (index, reason)
    seconds: list[float] = field(default_factory=list)  # per meshed frame
    bytes: list[int] = field(default_factory=list)
    vertices: list[int] = field(default_factory=list)
    faces: list[int] = field(default_factory=list)
    wall_s: float = 0.0

    def add(self, result: FrameResult) -> None:
        self.meshed += 1
        self.seconds.append(result.seconds)
        self.bytes.append(len(result.data))
        self.vertices.append(result.mesh.num_vertices)
        self.faces.append(result.mesh.num_faces)

    def summary(self) -> dict:
        med = float(np.median(self.seconds)) if self.seconds else 0.0
        return {
            "kind": "reconstruction", "input": self.input, "method": self.method,
            "frames": self.frames, "meshed": self.meshed,
            "skipped": [{"frame": i, "reason": r} for i, r in self.skipped],
            "seconds_per_frame_median": med,
            "frames_per_second": 1.0 / med if med > 0 else 0.0,
            "bytes_per_frame_mean": float(np.mean(self.bytes)) if self.bytes else 0.0,
            "vertices_mean": float(np.mean(self.vertices)) if self.vertices else 0.0,
            "faces_mean": float(np.mean(self.faces)) if self.faces else 0.0,
            "wall_s": self.wall_s,
        }

    def lines(self) -> list[str]:
        s = self.summary()
        out = [f"reconstruct: {self.frames} frames from {self.input} -> {self.output}"]
        if self.meshed:
            out.append(f"  {self.method}: {self.meshed} meshes, "
                       f"{s['seconds_per_frame_median'] * 1000:.1f} ms/frame median "
                       f"({s['frames_per_second']:.1f} frames/s), "
                       f"{s['bytes_per_frame_mean'] / 1000:.1f} KB/frame (Draco), "
                       f"{s['vertices_mean']:.0f} vertices / {s['faces_mean']:.0f} faces mean")
        if self.skipped:
            shown = ", ".join(f"{i}" for i, _ in self.skipped[:10])
            more = f" (+{len(self.skipped) - 10} more)" if len(self.skipped) > 10 else ""
            out.append(f"  skipped {len(self.skipped)} frames without a surface: {shown}{more}; "
                       f"first: {self.skipped[0][1]}")
        out.append(f"  total {self.wall_s:.1f} s")
        return out


def run_frames(frames: Iterable[RGBDFrame], params: ReconstructParams, report: Report,
               emit: Callable[[RGBDFrame, FrameResult], None], max_frames: int | None = None) -> None:
    """Reconstruct every frame, hand each result to `emit`; empty frames are skipped and counted."""
    for frame in frames:
        if max_frames is not None and report.frames >= max_frames:
            break
        report.frames += 1
        try:
            result = reconstruct_frame(frame, params)
        except EmptyFrameError as e:
            report.skipped.append((frame.index, str(e)))
            continue
        emit(frame, result)
        report.add(result)

