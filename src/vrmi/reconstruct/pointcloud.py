"""Depth image -> clean, oriented point cloud of the hand.

Stages, in order: foreground mask (the pose pipeline's hand mask when there
is one, else a depth range), back-projection through the intrinsics, voxel
down-sampling, statistical outlier removal, normal estimation (normals turned
towards the camera, which is what Poisson needs to know inside from outside).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from vrmi.reconstruct.geometry import Cloud, from_o3d_cloud, to_o3d_cloud
from vrmi.reconstruct.rgbd import EmptyFrameError, RGBDFrame
from vrmi.records import Intrinsics


@dataclass(frozen=True)
class CloudParams:
    """Point-cloud stage parameters; lengths in metres."""

    depth_range: tuple[float, float] | None = None  # keep near <= z <= far; None: automatic band
    band_m: float = 0.15  # automatic range: nearest surface .. nearest + band
    largest_component: bool = True  # keep only the biggest connected region of the mask
    voxel_m: float = 0.003  # voxel down-sampling size; 0 to keep every point
    outlier_neighbours: int = 20  # statistical outlier removal: neighbours looked at
    outlier_std: float = 2.0  # ... and how many standard deviations count as an outlier
    normal_radius_m: float = 0.012  # hybrid KD-tree search radius for normals
    normal_max_nn: int = 30


def foreground_mask(frame: RGBDFrame, params: CloudParams = CloudParams()) -> np.ndarray:
    """(H, W) bool: the pixels that belong to the hand.

    The frame's hand mask (from the pose pipeline) wins when it covers valid
    depth; otherwise a depth range: explicit, or the nearest surface with at
    least 200 pixels (flying pixels are fewer) plus band_m behind it.
    """
    depth = frame.depth
    valid = depth > 0
    what = frame.name or f"frame {frame.index}"
    if not valid.any():
        raise EmptyFrameError(f"{what}: empty frame (no valid depth)")
    if frame.mask is not None and (frame.mask & valid).any():
        mask = frame.mask & valid
    else:
        if params.depth_range is not None:
            near, far = params.depth_range
        else:
            near = _nearest_surface(depth[valid])
            far = near + params.band_m
        mask = valid & (depth >= near) & (depth <= far)
        if not mask.any():
            raise EmptyFrameError(f"{what}: all background (no depth between {near:.3f} m and {far:.3f} m)")
    if params.largest_component:
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
        if n > 2:
            mask = labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return mask


def _nearest_surface(z: np.ndarray, bin_m: float = 0.01, min_pixels: int = 200) -> float:
    """Front of the nearest 1 cm depth slab holding min_pixels (fewer for tiny masks)."""
    hist = np.bincount(((z - z.min()) / bin_m).astype(np.int64))
    hit = np.flatnonzero(hist >= min(min_pixels, max(1, z.size // 10)))
    return float(z.min() + hit[0] * bin_m) if len(hit) else float(z.min())


def pixel_rays(intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel (x/z, y/z) of the viewing ray, each (H, W) float32."""
    u = (np.arange(intr.width, dtype=np.float32) - np.float32(intr.cx)) / np.float32(intr.fx)
    v = (np.arange(intr.height, dtype=np.float32) - np.float32(intr.cy)) / np.float32(intr.fy)
    size = (intr.height, intr.width)
    return np.broadcast_to(u[None, :], size), np.broadcast_to(v[:, None], size)


def backproject(frame: RGBDFrame, mask: np.ndarray) -> Cloud:
    """Masked pixels -> camera-space points (N, 3) m, with colours when the frame has them."""
    rx, ry = pixel_rays(frame.intrinsics)
    z = frame.depth[mask].astype(np.float64)
    pts = np.stack([rx[mask] * z, ry[mask] * z, z], axis=1)
    colors = frame.color[mask].astype(np.float64) / 255.0 if frame.color is not None else None
    return Cloud(pts, None, colors)


def clean_cloud(cloud: Cloud, params: CloudParams = CloudParams(), what: str = "cloud") -> Cloud:
    """Voxel down-sample, drop statistical outliers, estimate normals facing the camera (origin)."""
    pc = to_o3d_cloud(cloud)
    if params.voxel_m > 0:
        pc = pc.voxel_down_sample(params.voxel_m)
    if params.outlier_neighbours > 0 and len(pc.points) > params.outlier_neighbours:
        pc, _ = pc.remove_statistical_outlier(params.outlier_neighbours, params.outlier_std)
    if len(pc.points) < 10:
        raise EmptyFrameError(f"{what}: all background ({len(pc.points)} points left after cleaning)")
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(params.normal_radius_m, params.normal_max_nn))
    pc.orient_normals_towards_camera_location(np.zeros(3))
    return from_o3d_cloud(pc)


def frame_cloud(frame: RGBDFrame, params: CloudParams = CloudParams()) -> Cloud:
    """The whole point-cloud stage for one frame: the hand's cleaned, oriented points."""
    mask = foreground_mask(frame, params)
    return clean_cloud(backproject(frame, mask), params, frame.name or f"frame {frame.index}")
