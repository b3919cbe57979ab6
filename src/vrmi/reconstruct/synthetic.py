"""Exact synthetic depth of the posed hand model, by Open3D ray casting.

Ground truth for accuracy tests and the benchmark: the depth of every pixel is
the exact distance along z to the true mesh, so any error measured afterwards
belongs to the reconstruction, not to the renderer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from vrmi.reconstruct.geometry import Mesh
from vrmi.reconstruct.rgbd import RGBDFrame, make_frame
from vrmi.records import Intrinsics
from vrmi.render.raycast import open3d_tensor

DEFAULT_INTRINSICS = Intrinsics(600.0, 600.0, 319.5, 239.5, 640, 480, "synthetic")


@dataclass(frozen=True)
class SyntheticView:
    frame: RGBDFrame  # depth (and a flat skin colour) as a camera would see it
    camera_from_world: np.ndarray  # (4, 4) the camera's pose: x_cam = T @ x_world


def posed_hand(side: str = "right", curl: float = 0.0, distance_m: float = 0.4,
               seed: int | None = None) -> Mesh:
    """The mean-shape hand model, palm towards -z (the camera), wrist `distance_m` ahead.

    curl: 0 flat .. 1 fist-ish, bends every finger joint about the model x axis.
    seed: when given, adds small random joint rotations (a different pose per seed).
    """
    from vrmi.hand import load_hand_model

    model = load_hand_model(side)
    rest = model.rest(model.mean_shape())
    J = model.num_joints
    rotvec = np.zeros((J, 3))
    # Root: model +y (fingers) -> camera -y (up in the image), model +z (back of the
    # hand) -> camera +z (away), so the camera looks at the palm.
    root = np.array([np.pi, 0.0, 0.0])
    rotvec[0] = root
    for f in model.finger_joints:
        for j in f:
            rotvec[j, 0] = -0.5 * curl  # flexion towards the palm
    if seed is not None:
        rng = np.random.default_rng(seed)
        rotvec[1:] += rng.normal(0, 0.12, size=(J - 1, 3))
    quats = _rotvec_to_quat(rotvec)
    verts, _ = model.pose(rest, quats, np.array([0.0, 0.08, distance_m]))
    return Mesh(verts.astype(np.float32), model.faces.astype(np.int32))


def _rotvec_to_quat(rv: np.ndarray) -> np.ndarray:
    angle = np.linalg.norm(rv, axis=1, keepdims=True)
    axis = np.divide(rv, angle, out=np.zeros_like(rv), where=angle > 0)
    return np.concatenate([axis * np.sin(angle / 2), np.cos(angle / 2)], axis=1)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, -1.0, 0.0])) -> np.ndarray:
    """(4, 4) camera_from_world for a camera at `eye` looking at `target` (OpenCV axes)."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world coordinates
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T


def render_depth(mesh: Mesh, camera_from_world: np.ndarray = np.eye(4),
                 intrinsics: Intrinsics = DEFAULT_INTRINSICS, index: int = 0) -> SyntheticView:
    """Ray-cast the mesh (world space, metres) into a depth frame; 0 where rays miss."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(open3d_tensor(mesh.vertices.astype(np.float32)),
                        open3d_tensor(mesh.faces.astype(np.uint32)))
    # Own rays rather than create_rays_pinhole: Open3D puts pixel centres at u + 0.5,
    # while the intrinsics (OpenCV convention, as everywhere in vrmi) put them at u.
    R, t = camera_from_world[:3, :3], camera_from_world[:3, 3]
    u, v = np.meshgrid(np.arange(intrinsics.width), np.arange(intrinsics.height))
    d_cam = np.stack([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy,
                      np.ones(u.shape)], axis=-1)  # camera-z component 1: t_hit is depth
    eye = -R.T @ t
    rays = np.concatenate([np.broadcast_to(eye, d_cam.shape), d_cam @ R], axis=-1).astype(np.float32)
    z_cam = scene.cast_rays(open3d_tensor(rays))["t_hit"].numpy()
    depth = np.where(np.isfinite(z_cam), z_cam, 0.0).astype(np.float32)
    color = np.zeros(depth.shape + (3,), dtype=np.uint8)
    color[depth > 0] = (224, 172, 150)  # flat skin tone: enough for coloured ICP to run, not to help it
    frame = make_frame(index, index / 30.0, depth, 1.0, intrinsics, color, f"synthetic view {index}")
    return SyntheticView(frame, camera_from_world)
