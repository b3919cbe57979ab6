"""Per-frame meshes in a session, and export to PLY / GLB.

A thin layer over vrmi.recording: each mesh is one Draco blob on MESH_CHANNEL
with meta {"format": "draco", "frame", "vertices", "faces", "method", "seconds"}.
The session's header is a mesh-only one (MeshSessionHeader: the camera and the frame
rate); reconstruction has no hand model and no /vrmi/pose frames.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vrmi.errors import VrmiError
from vrmi.reconstruct.codec import decode_mesh
from vrmi.reconstruct.geometry import Mesh
from vrmi.reconstruct.pipeline import (
    FrameResult,
    ReconstructParams,
    Report,
    reconstruct_views,
    run_frames,
)
from vrmi.reconstruct.rgbd import RGBDFrame
from vrmi.records import Intrinsics, MeshSessionHeader

if TYPE_CHECKING:
    import trimesh

MESH_CHANNEL = "/vrmi/mesh"


class MeshSessionWriter:
    """Writes FrameResults into a session; the file appears at `path` only on a clean close()."""

    def __init__(self, path: str | Path, intrinsics: Intrinsics, fps: float, method: str = ""):
        from vrmi.recording import SessionWriter

        self.path = Path(path)
        self.method = method
        self._writer = SessionWriter(self.path, MeshSessionHeader(intrinsics, float(fps)))

    def write(self, result: FrameResult) -> None:
        self._writer.write_blob(MESH_CHANNEL, result.time_s, result.data, {
            "format": "draco", "frame": int(result.index), "vertices": int(result.mesh.num_vertices),
            "faces": int(result.mesh.num_faces), "method": self.method, "seconds": float(result.seconds)})

    def close(self, summary: dict | None = None) -> None:
        if summary is not None:
            self._writer.write_summary(summary)
        self._writer.close()

    def discard(self) -> None:
        """Stop and remove everything written: bad input leaves no file behind."""
        self._writer.abort()
        Path(self._writer.partial_path).unlink(missing_ok=True)


def read_meshes(session_path: str | Path) -> list[tuple[float, dict, Mesh]]:
    """(time_s, meta, Mesh) of every mesh in a session, in time order."""
    from vrmi.recording import open_session

    session = open_session(session_path)
    blobs = session.blobs(MESH_CHANNEL)
    if not blobs:
        raise VrmiError(f"{session_path}: no meshes in this session (channel {MESH_CHANNEL} is empty)")
    return [(t, meta, decode_mesh(data)) for t, meta, data in blobs]


def export_meshes(session_path: str | Path, out_path: str | Path) -> list[Path]:
    """Write a session's meshes as PLY files (one per frame, into folder out_path)
    or one GLB (out_path ending .glb: one named node per frame, "frame_00012").

    Written under a temporary name and renamed, so a failure leaves nothing. Returns the files.
    """
    out = Path(out_path)
    meshes = read_meshes(session_path)
    if out.suffix.lower() == ".glb":
        import trimesh

        scene = trimesh.Scene()
        for _, meta, m in meshes:
            name = f"frame_{int(meta.get('frame', 0)):05d}"
            scene.add_geometry(_trimesh(m), node_name=name, geom_name=name)
        out.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=out.name + ".", suffix=".tmp", dir=out.parent)
        os.close(fd)
        try:
            Path(tmp).write_bytes(scene.export(file_type="glb"))
            os.replace(tmp, out)
        finally:
            Path(tmp).unlink(missing_ok=True)
        return [out]
    if out.suffix:
        raise VrmiError(f"{out}: export meshes to a .glb file or to a folder (one .ply per frame)")
    if out.exists() and any(out.iterdir()):
        raise VrmiError(f"{out}: folder exists and is not empty")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_dir = Path(tempfile.mkdtemp(prefix=out.name + ".", suffix=".tmp", dir=out.parent))
    try:
        names = []
        for _, meta, m in meshes:
            name = f"frame_{int(meta.get('frame', 0)):05d}.ply"
            _trimesh(m).export(tmp_dir / name, file_type="ply")
            names.append(name)
        if out.exists():
            out.rmdir()
        os.replace(tmp_dir, out)
    finally:
        if tmp_dir.exists():
            shutil.rmtree(tmp_dir)
    return [out / n for n in names]


def _trimesh(m: Mesh) -> trimesh.Trimesh:
    import trimesh

    colors = None
    if m.colors is not None:
        colors = np.concatenate([m.colors, np.full((len(m.colors), 1), 255, np.uint8)], axis=1)
    return trimesh.Trimesh(vertices=m.vertices, faces=m.faces, vertex_colors=colors, process=False)


def reconstruct(source: Iterable[RGBDFrame], out_path: str | Path,
                params: ReconstructParams | None = None, max_frames: int | None = None,
                views: bool = False) -> Report:
    """Reconstruct every frame of `source` into the session `out_path`; returns a Report.

    source: any iterable of RGBDFrame with a `name` (sources.py, stereo.py,
    monocular.py, cameras.py). views: merge all frames as views of one hand into
    a single mesh (reconstruct_views) instead of one mesh per frame.
    Empty / all-background frames are skipped and listed; if no frame gives a
    mesh: VrmiError and no file. The session appears at out_path only when complete.
    """
    import time

    params = params or ReconstructParams()
    t0 = time.perf_counter()
    report = Report(str(getattr(source, "name", source)), str(out_path), params.method)
    writer: MeshSessionWriter | None = None

    def emit(frame: RGBDFrame, result: FrameResult) -> None:
        nonlocal writer
        if writer is None:  # opened late: a source that fails on its first frame leaves no file
            writer = MeshSessionWriter(out_path, frame.intrinsics, getattr(source, "fps", 0.0), params.method)
        writer.write(result)

    try:
        if views:
            frames: list[RGBDFrame] = []
            for f in source:
                if max_frames is not None and len(frames) >= max_frames:
                    break
                frames.append(f)
            report.frames = len(frames)
            result = reconstruct_views(frames, None, params)
            emit(frames[0], result)
            report.add(result)
        else:
            run_frames(source, params, report, emit, max_frames)
        if writer is None:
            reason = report.skipped[0][1] if report.skipped else "no frames"
            raise VrmiError(f"{report.input}: no frame gave a surface ({reason})")
        report.wall_s = time.perf_counter() - t0
        writer.close(report.summary())
    except BaseException:
        if writer is not None:
            writer.discard()
        raise
    finally:
        close = getattr(source, "close", None)
        if close is not None:
            close()
    return report
