"""Registration of views: bring the palm side and the back side into one frame.

ICP refines a rough alignment; it does not find one. The rough alignment comes
from the caller (the pose pipeline's wrist pose, or the turntable angle), or,
when none is given, from FPFH features matched with RANSAC (global_init).
Point-to-plane ICP is the default; coloured ICP adds photometric alignment
when the views have colour and texture.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from vrmi.errors import VrmiError
from vrmi.reconstruct.geometry import Cloud, from_o3d_cloud, to_o3d_cloud

reg = o3d.pipelines.registration


@dataclass(frozen=True)
class RegistrationParams:
    method: str = "point-to-plane"  # "point-to-plane", "point-to-point" or "colored"
    # Coarse to fine: (voxel size, correspondence distance) per level, metres.
    levels: tuple[tuple[float, float], ...] = ((0.0, 0.01), (0.0, 0.005), (0.0, 0.002))
    iterations: int = 50  # per level
    normal_radius_m: float = 0.012


@dataclass(frozen=True)
class Registration:
    transform: np.ndarray  # (4, 4) target_from_source
    fitness: float  # fraction of source points with a correspondence at the last level
    rmse_m: float  # RMS correspondence distance at the last level


def register(source: Cloud, target: Cloud, init: np.ndarray | None = None,
             params: RegistrationParams = RegistrationParams()) -> Registration:
    """Align `source` onto `target` (both need normals; colour for "colored")."""
    if params.method not in ("point-to-plane", "point-to-point", "colored"):
        raise VrmiError(f"registration: unknown method {params.method!r}")
    if params.method == "colored" and (source.colors is None or target.colors is None):
        raise VrmiError("registration: coloured ICP needs colour on both views")
    src, tgt = to_o3d_cloud(source), to_o3d_cloud(target)
    T = global_init(source, target) if init is None else np.asarray(init, dtype=np.float64)
    result = None
    for voxel, max_dist in params.levels:
        s, t = (src.voxel_down_sample(voxel), tgt.voxel_down_sample(voxel)) if voxel > 0 else (src, tgt)
        for pc in (s, t):
            if not pc.has_normals():
                pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(params.normal_radius_m, 30))
        criteria = reg.ICPConvergenceCriteria(max_iteration=params.iterations)
        if params.method == "colored":
            result = reg.registration_colored_icp(
                s, t, max_dist, T, reg.TransformationEstimationForColoredICP(), criteria)
        elif params.method == "point-to-plane":
            result = reg.registration_icp(
                s, t, max_dist, T, reg.TransformationEstimationPointToPlane(), criteria)
        else:
            result = reg.registration_icp(
                s, t, max_dist, T, reg.TransformationEstimationPointToPoint(), criteria)
        T = result.transformation
    assert result is not None
    if result.fitness == 0:
        raise VrmiError("registration: the views do not overlap under the initial alignment")
    return Registration(np.asarray(T).copy(), float(result.fitness), float(result.inlier_rmse))


def global_init(source: Cloud, target: Cloud, voxel_m: float = 0.005, seed: int = 0) -> np.ndarray:
    """Rough target_from_source from FPFH feature matches and RANSAC (no prior needed)."""
    o3d.utility.random.seed(seed)
    feats = []
    clouds = []
    for c in (source, target):
        pc = to_o3d_cloud(c).voxel_down_sample(voxel_m)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(2.5 * voxel_m, 30))
        # Open3D's stubs lose indices' default (every point); an empty list would mean none.
        search = o3d.geometry.KDTreeSearchParamHybrid(5 * voxel_m, 100)
        feats.append(reg.compute_fpfh_feature(pc, search))  # type: ignore[call-arg]
        clouds.append(pc)
    result = reg.registration_ransac_based_on_feature_matching(
        clouds[0], clouds[1], feats[0], feats[1], True, 1.5 * voxel_m,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
         reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel_m)],
        reg.RANSACConvergenceCriteria(100_000, 0.999))
    return np.asarray(result.transformation).copy()


def merge_views(views: list[Cloud], inits: list[np.ndarray | None] | None = None,
                params: RegistrationParams = RegistrationParams(),
                voxel_m: float = 0.003) -> tuple[Cloud, list[Registration]]:
    """Register every view onto the growing merge of the ones before, in order.

    views[0] defines the frame; inits[i]: rough views[0]_from_views[i] (None: global).
    Each view keeps its normals (they face its own camera, i.e. out of the hand),
    so the merged cloud is ready for Poisson. Returns (merged, one Registration per view).
    """
    if not views:
        raise VrmiError("registration: no views to merge")
    inits = inits or [None] * len(views)
    merged = views[0]
    results = [Registration(np.eye(4), 1.0, 0.0)]
    for view, init in zip(views[1:], inits[1:]):
        r = register(view, merged, init, params)
        results.append(r)
        moved = view.transformed(r.transform)
        merged = _concat(merged, moved)
    pc = to_o3d_cloud(merged)
    if voxel_m > 0:
        pc = pc.voxel_down_sample(voxel_m)  # averages normals of coincident points too
        pc.normalize_normals()
    return from_o3d_cloud(pc), results


def _concat(a: Cloud, b: Cloud) -> Cloud:
    normals = np.vstack([a.normals, b.normals]) if a.normals is not None and b.normals is not None else None
    colors = np.vstack([a.colors, b.colors]) if a.colors is not None and b.colors is not None else None
    return Cloud(np.vstack([a.points, b.points]), normals, colors)
