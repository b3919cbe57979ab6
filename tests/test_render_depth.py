"""The rasterised silhouette and depth map (render/depth.py) against Open3D's ray cast through
each pixel centre (render/raycast.py), on the synthetic sample's true poses."""

from __future__ import annotations

import json

import numpy as np

from vrmi.hand import HandShape
from vrmi.render import RayCaster
from vrmi.render.depth import depth_map, silhouette


def _camera(sample):
    intr = json.loads((sample / "intrinsics.json").read_text())
    K = np.array([[intr["fx"], 0, intr["cx"]], [0, intr["fy"], intr["cy"]], [0, 0, 1.0]])
    return K, intr["width"], intr["height"]


def _poses(sample, model, shift=(0.0, 0.0, 0.0)):
    truth = np.load(sample / "truth.npz")
    rest = model.rest(HandShape(truth["betas"], float(truth["scale"])))
    for i in range(0, len(truth["quats"]), 6):
        yield model.pose(rest, truth["quats"][i], truth["translations"][i] + shift)[0]


def test_silhouette_and_depth_agree_with_the_ray_cast(sample, right_hand):
    K, w, h = _camera(sample)
    caster = RayCaster(K, w, h)
    # Shifted half a hand to the side too: the mesh cut by the image's edge.
    for shift in ((0.0, 0.0, 0.0), (0.12, 0.0, 0.0)):
        for vertices in _poses(sample, right_hand, shift):
            hit = caster.cast(vertices, right_hand.faces)
            mask = silhouette(vertices, right_hand.faces, K, w, h) > 0
            assert (mask & hit.mask).sum() / max((mask | hit.mask).sum(), 1) > 0.99
            depth, (x0, y0, x1, y1) = depth_map(vertices, right_hand.faces, K, w, h)
            full = np.full((h, w), np.inf, np.float32)
            full[y0:y1, x0:x1] = depth
            assert (np.isfinite(full) == mask).all()
            both = mask & hit.mask
            assert np.abs(full[both] - hit.depth[both]).max() < 1e-5  # metres


def test_a_mesh_outside_or_behind_the_camera_draws_nothing(sample, right_hand):
    K, w, h = _camera(sample)
    vertices = next(_poses(sample, right_hand))
    for away in (vertices + [5.0, 0, 0], vertices * [1, 1, -1]):
        assert not silhouette(away, right_hand.faces, K, w, h).any()
        assert not np.isfinite(depth_map(away, right_hand.faces, K, w, h)[0]).any()
    # A hand reaching through the camera's plane: only the faces wholly in front are drawn.
    through = vertices - [0, 0, vertices[:, 2].mean()]
    mask = silhouette(through, right_hand.faces, K, w, h)
    depth = depth_map(through, right_hand.faces, K, w, h)[0]
    assert np.all(depth[np.isfinite(depth)] > 0)
    assert mask.dtype == np.uint8 and set(np.unique(mask)) <= {0, 255}
