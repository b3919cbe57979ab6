"""Geometric accuracy of a reconstruction against the true mesh.

Distances are exact point-to-triangle distances (Open3D RaycastingScene), not
point-to-sample approximations. A camera sees only part of the hand, so the
truth side is the *visible* part of the true surface:

- accuracy: reconstruction samples -> the whole true mesh (invented surface is
  penalised wherever it is away from the real hand);
- completeness: true-surface samples visible from the cameras -> reconstruction.

Chamfer distance = (mean accuracy + mean completeness) / 2; F-score at tau =
harmonic mean of precision (accuracy <= tau) and recall (completeness <= tau).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from vrmi.reconstruct.geometry import Mesh, to_o3d_mesh
from vrmi.render.raycast import open3d_tensor


@dataclass(frozen=True)
class Accuracy:
    chamfer_m: float
    accuracy_m: float  # mean distance reconstruction -> truth
    completeness_m: float  # mean distance visible truth -> reconstruction
    fscore: dict[float, float]  # tau (m) -> F-score in [0, 1]
    precision: dict[float, float]
    recall: dict[float, float]


def _scene(mesh: Mesh) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(open3d_tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                        open3d_tensor(np.asarray(mesh.faces, dtype=np.uint32)))
    return scene


def sample_surface(mesh: Mesh, n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) points uniformly over the mesh's area."""
    m = to_o3d_mesh(mesh)
    np.random.seed(seed)  # Open3D's uniform sampler draws from its own generator; keep runs comparable
    o3d.utility.random.seed(seed)
    return np.asarray(m.sample_points_uniformly(n).points)


def visible_samples(mesh: Mesh, cameras_from_world: list[np.ndarray], n: int = 100_000,
                    seed: int = 0, tol_m: float = 1e-4) -> np.ndarray:
    """Samples of the true surface that at least one camera sees (nothing in front of them).

    Field of view is not checked: the test and benchmark views frame the whole hand.
    """
    pts = sample_surface(mesh, n, seed)
    scene = _scene(mesh)
    seen = np.zeros(len(pts), dtype=bool)
    for T in cameras_from_world:
        eye = -T[:3, :3].T @ T[:3, 3]
        d = pts - eye
        dist = np.linalg.norm(d, axis=1)
        rays = np.concatenate([np.broadcast_to(eye, pts.shape), d / dist[:, None]], axis=1).astype(np.float32)
        t = scene.cast_rays(open3d_tensor(rays))["t_hit"].numpy()
        seen |= t >= dist - tol_m
    return pts[seen]


def evaluate(recon: Mesh, truth: Mesh, truth_visible: np.ndarray,
             taus_m: tuple[float, ...] = (0.002, 0.005), n: int = 100_000, seed: int = 1) -> Accuracy:
    """Chamfer distance and F-scores of `recon` against `truth`; truth_visible from visible_samples()."""
    rec_pts = sample_surface(recon, n, seed).astype(np.float32)
    acc = _scene(truth).compute_distance(open3d_tensor(rec_pts)).numpy()
    comp = _scene(recon).compute_distance(open3d_tensor(truth_visible.astype(np.float32))).numpy()
    prec = {t: float(np.mean(acc <= t)) for t in taus_m}
    rec = {t: float(np.mean(comp <= t)) for t in taus_m}
    f = {t: (2 * prec[t] * rec[t] / (prec[t] + rec[t]) if prec[t] + rec[t] > 0 else 0.0) for t in taus_m}
    return Accuracy(float((acc.mean() + comp.mean()) / 2), float(acc.mean()), float(comp.mean()),
                    f, prec, rec)
