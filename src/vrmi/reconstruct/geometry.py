"""The two plain geometry types the stages pass along, and their Open3D twins.

Open3D does the numerical work; these dataclasses are what crosses module
boundaries so that callers (tests, the CLI, storage) need no Open3D objects.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d


@dataclass(frozen=True)
class Cloud:
    """Points in one camera's space, metres.

    points: (N, 3) float64; normals: (N, 3) unit, facing the camera that saw
    them, or None; colors: (N, 3) float64 RGB in [0, 1], or None.
    """

    points: np.ndarray
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.points)

    def transformed(self, T: np.ndarray) -> Cloud:
        """This cloud under a 4x4 rigid transform."""
        R, t = T[:3, :3], T[:3, 3]
        normals = None if self.normals is None else self.normals @ R.T
        return Cloud(self.points @ R.T + t, normals, self.colors)


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh, metres.

    vertices: (V, 3) float32; faces: (F, 3) int32 counter-clockwise seen from
    outside (from the camera for single-view meshes); colors: (V, 3) uint8 RGB or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None

    @property
    def num_vertices(self) -> int:
        return len(self.vertices)

    @property
    def num_faces(self) -> int:
        return len(self.faces)


def to_o3d_cloud(cloud: Cloud) -> o3d.geometry.PointCloud:
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(cloud.points, dtype=np.float64)))
    if cloud.normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.asarray(cloud.normals, dtype=np.float64))
    if cloud.colors is not None:
        pc.colors = o3d.utility.Vector3dVector(np.asarray(cloud.colors, dtype=np.float64))
    return pc


def from_o3d_cloud(pc: o3d.geometry.PointCloud) -> Cloud:
    return Cloud(
        np.asarray(pc.points).copy(),
        np.asarray(pc.normals).copy() if pc.has_normals() else None,
        np.asarray(pc.colors).copy() if pc.has_colors() else None,
    )


def to_o3d_mesh(mesh: Mesh) -> o3d.geometry.TriangleMesh:
    m = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(mesh.vertices, dtype=np.float64)),
        o3d.utility.Vector3iVector(np.asarray(mesh.faces, dtype=np.int32)),
    )
    if mesh.colors is not None:
        m.vertex_colors = o3d.utility.Vector3dVector(np.asarray(mesh.colors, dtype=np.float64) / 255.0)
    return m


def from_o3d_mesh(m: o3d.geometry.TriangleMesh) -> Mesh:
    colors = None
    if m.has_vertex_colors():
        colors = np.clip(np.asarray(m.vertex_colors) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return Mesh(np.asarray(m.vertices, dtype=np.float32), np.asarray(m.triangles, dtype=np.int32), colors)
