"""Surface reconstruction from an oriented cloud: screened Poisson and ball pivoting.

Both are the original system's offline methods, with Open3D's parameters
exposed. Poisson fits a closed implicit surface, so for a partial (one- or
two-view) cloud it invents surface where nothing was seen; we trim vertices
with low sample density and vertices far from every input point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from vrmi.errors import VrmiError
from vrmi.reconstruct.geometry import Cloud, Mesh, from_o3d_mesh, to_o3d_cloud


@dataclass(frozen=True)
class PoissonParams:
    depth: int = 8  # octree depth: 2^depth cells across the cloud's box
    scale: float = 1.1  # box enlargement around the points
    linear_fit: bool = False
    density_quantile: float = 0.02  # drop vertices whose density is in the lowest quantile
    trim_distance_m: float = 0.006  # drop vertices farther than this from any input point; 0: off


@dataclass(frozen=True)
class BallPivotingParams:
    radii_m: tuple[float, ...] | None = None  # ball radii; None: radius_factors x mean point spacing
    radius_factors: tuple[float, ...] = (1.0, 2.0, 4.0)


def poisson(cloud: Cloud, params: PoissonParams = PoissonParams(), what: str = "cloud") -> Mesh:
    """Screened Poisson surface of an oriented cloud (normals required)."""
    if cloud.normals is None:
        raise VrmiError(f"{what}: Poisson needs normals")
    pc = to_o3d_cloud(cloud)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pc, depth=params.depth, scale=params.scale, linear_fit=params.linear_fit)
    dens = np.asarray(densities)
    drop = np.zeros(len(dens), dtype=bool)
    if params.density_quantile > 0 and len(dens):
        drop |= dens < np.quantile(dens, params.density_quantile)
    if params.trim_distance_m > 0 and len(dens):
        dist, _ = cKDTree(cloud.points).query(np.asarray(mesh.vertices), k=1,
                                              distance_upper_bound=params.trim_distance_m)
        drop |= ~np.isfinite(dist)
    mesh.remove_vertices_by_mask(drop.tolist())
    mesh.remove_unreferenced_vertices()
    if len(mesh.triangles) == 0:
        raise VrmiError(f"{what}: Poisson produced no surface")
    return from_o3d_mesh(mesh)


def ball_pivoting(cloud: Cloud, params: BallPivotingParams = BallPivotingParams(),
                  what: str = "cloud") -> Mesh:
    """Ball-pivoting mesh through the cloud's points (normals required)."""
    if cloud.normals is None:
        raise VrmiError(f"{what}: ball pivoting needs normals")
    pc = to_o3d_cloud(cloud)
    radii = params.radii_m
    if radii is None:
        spacing = float(np.mean(np.asarray(pc.compute_nearest_neighbor_distance())))
        radii = tuple(spacing * f for f in params.radius_factors)
    mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(
        pc, o3d.utility.DoubleVector(list(radii)))
    mesh.remove_unreferenced_vertices()
    if len(mesh.triangles) == 0:
        raise VrmiError(f"{what}: ball pivoting produced no surface (radii {radii} m too small?)")
    return from_o3d_mesh(mesh)
