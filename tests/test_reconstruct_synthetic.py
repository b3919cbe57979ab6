"""Accuracy of every reconstruction path on exact synthetic depth of the hand model."""

from __future__ import annotations

import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vrmi.reconstruct import (
    Mesh,
    ReconstructParams,
    decode_mesh,
    encode_mesh,
    reconstruct_frame,
    reconstruct_views,
)
from vrmi.reconstruct.accuracy import evaluate, visible_samples
from vrmi.reconstruct.pointcloud import frame_cloud
from vrmi.reconstruct.registration import register
from vrmi.reconstruct.synthetic import look_at, posed_hand, render_depth


@pytest.fixture(scope="module")
def hand() -> Mesh:
    return posed_hand(curl=0.3)


@pytest.fixture(scope="module")
def front(hand):
    view = render_depth(hand)
    return view, visible_samples(hand, [view.camera_from_world], n=50_000)


def _orbit(hand: Mesh, degrees: float) -> np.ndarray:
    """camera_from_world of a camera 0.4 m from the hand's centre, turned about the vertical."""
    c = hand.vertices.mean(0).astype(float)
    th = np.radians(degrees)
    return look_at(c + 0.4 * np.array([np.sin(th), 0.0, -np.cos(th)]), c)


def test_render_is_exact(hand, front):
    view, _ = front
    f = view.frame
    assert 15_000 < (f.depth > 0).sum() < 60_000  # the hand fills a plausible part of the image
    assert 0.35 < f.depth[f.depth > 0].min() < f.depth.max() < 0.5


@pytest.mark.parametrize("method, chamfer_mm, f2", [("realtime", 1.0, 0.95), ("poisson", 3.0, 0.85),
                                                    ("ball-pivoting", 3.0, 0.9)])
def test_single_view_accuracy(hand, front, method, chamfer_mm, f2):
    view, vis = front
    r = reconstruct_frame(view.frame, ReconstructParams(method=method))
    acc = evaluate(r.mesh, hand, vis, n=50_000)
    assert acc.chamfer_m * 1000 <= chamfer_mm, acc
    assert acc.fscore[0.002] >= f2, acc
    assert acc.fscore[0.005] >= 0.95, acc
    assert len(r.data) <= 150_000


def test_realtime_is_fast_and_small(front):
    view, _ = front
    params = ReconstructParams(method="realtime")
    reconstruct_frame(view.frame, params)  # warm-up
    t0 = time.perf_counter()
    results = [reconstruct_frame(view.frame, params) for _ in range(10)]
    per_frame = (time.perf_counter() - t0) / 10
    assert per_frame < 0.1, f"{per_frame * 1000:.1f} ms per frame"
    assert max(len(r.data) for r in results) < 150_000


def test_draco_round_trip_keeps_geometry(front):
    view, _ = front
    mesh = reconstruct_frame(view.frame).mesh
    back = decode_mesh(encode_mesh(mesh))
    assert back.num_faces == mesh.num_faces
    assert back.num_vertices == mesh.num_vertices
    # 12-bit grid over a ~20 cm box: every vertex within 0.1 mm of an original one.
    from scipy.spatial import cKDTree

    d, _ = cKDTree(mesh.vertices).query(back.vertices)
    assert d.max() < 1e-4


def _perturbed(T: np.ndarray, centre: np.ndarray, deg: float, mm: float, seed: int) -> np.ndarray:
    """T followed by a rotation about `centre` and a shift: a rough initial guess."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    R = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(deg)).as_matrix()
    shift = rng.normal(size=3)
    P = np.eye(4)
    P[:3, :3], P[:3, 3] = R, centre - R @ centre + shift / np.linalg.norm(shift) * mm / 1000
    return P @ T


@pytest.mark.parametrize("method", ["point-to-plane", "colored"])
def test_icp_recovers_a_45_degree_view(hand, front, method):
    from vrmi.reconstruct import RegistrationParams

    T1 = _orbit(hand, 45)
    c0 = frame_cloud(front[0].frame)
    c1 = frame_cloud(render_depth(hand, T1, index=1).frame)
    truth = np.linalg.inv(T1)  # camera0 (= world) from camera1
    init = _perturbed(truth, hand.vertices.mean(0), 5.0, 5.0, seed=3)
    r = register(c1, c0, init, RegistrationParams(method=method))

    def rms_mm(T):
        moved = c1.points @ T[:3, :3].T + T[:3, 3]
        want = c1.points @ truth[:3, :3].T + truth[:3, 3]
        return 1000 * np.sqrt(np.mean(np.sum((moved - want) ** 2, axis=1)))

    assert rms_mm(init) > 4.0
    assert rms_mm(r.transform) < 0.5, (rms_mm(init), rms_mm(r.transform))


def test_palm_and_back_merge_into_one_hand(hand):
    """Five views turning the hand from palm to back (45 degree steps) -> one closed-ish hand."""
    cams = [_orbit(hand, a) for a in (0, 45, 90, 135, 180)]
    world_from_cam0 = np.linalg.inv(cams[0])
    frames = [render_depth(hand, T, index=i).frame for i, T in enumerate(cams)]
    centre = cams[0][:3, :3] @ hand.vertices.mean(0) + cams[0][:3, 3]
    inits = [None] + [_perturbed(cams[0] @ np.linalg.inv(T), centre, 4.0, 4.0, seed=i)
                      for i, T in enumerate(cams[1:])]
    r = reconstruct_views(frames, inits, ReconstructParams(method="poisson"))
    mesh = Mesh((r.mesh.vertices @ world_from_cam0[:3, :3].T + world_from_cam0[:3, 3]).astype(np.float32),
                r.mesh.faces)
    vis = visible_samples(hand, cams, n=50_000)
    acc = evaluate(mesh, hand, vis, n=50_000)
    assert acc.chamfer_m * 1000 <= 3.0, acc
    assert acc.fscore[0.005] >= 0.9, acc
    # Both sides are there: the mesh spans the hand's thickness in camera-0 depth.
    z = r.mesh.vertices[:, 2]
    assert z.max() - z.min() > 0.015
