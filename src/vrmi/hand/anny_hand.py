"""Build a HandModel from the open Anny hand (Apache-2.0 code, CC0 assets).

Anny's phenotype (gender, age, muscle, weight, height, proportions) drives its
blend shapes through a non-linear map evaluated in torch. We sample that
population once and keep a linear PCA space of vertices and joints, so that
everything downstream is numpy and MANO-shaped.
"""

from __future__ import annotations

import numpy as np

from vrmi.hand.canonical import (
    canonical_frame,
    fingertip_vertices,
    linear_shape_space,
    pack_uvs_square,
    split_uv_seams,
)
from vrmi.hand.model import HandModel

NUM_BETAS = 10
# Keypoint offsets from Anny's rotation centres to the landmarks MediaPipe and
# the MANO-based datasets mark, right hand, mm in the model frame (+y towards
# the fingers, +z out of the back), from bench/calibrate_keypoints.py (five clips of
# varied views, distances, motions and hands, neither of bench/pose.py's samples).
# The left hand is the mirror image, x negated (its own calibration agrees within 3 mm).
KEYPOINT_OFFSETS_MM = np.array([
    [0.3, 14.4, -1.8],  # wrist
    [-0.8, -4.4, -9.5], [-1.4, 5.9, -3.6], [4.6, 1.8, -0.8], [4.3, -4.3, 2.3],  # thumb
    [2.3, -8.1, -4.3], [0.5, -0.9, -5.2], [0.3, -0.3, -3.2], [0.8, -5.3, 2.5],  # index
    [-1.0, -6.2, -7.7], [-1.6, -0.3, -3.7], [-0.7, -2.2, -2.3], [-0.9, -7.0, 0.7],  # middle
    [-0.7, -5.3, -8.1], [-1.0, -0.1, -4.7], [-0.3, -0.8, -3.9], [-2.7, -6.3, -0.2],  # ring
    [-2.5, -5.8, -6.0], [-0.5, -1.5, -2.7], [0.4, -0.5, -2.4], [-2.2, -4.0, 0.8],  # little
])
NUM_SAMPLES = 400
_FINGER_BONES = [[f"finger{f}-{b}" for b in (1, 2, 3)] for f in range(1, 6)]


def build_anny_hand(side: str) -> HandModel:
    """side: "right" or "left". Takes a few seconds (minutes on Anny's first use)."""
    import anny
    import torch

    s = {"right": "R", "left": "L"}[side]
    m = anny.Anny(rig=f"anny-hand.{s}", topology=f"hand.{s}")
    names = [n.removesuffix(f".{s}") for n in m.bone_labels]
    finger_joints = np.array([[names.index(b) for b in bones] for bones in _FINGER_BONES])
    wrist = names.index("wrist")

    rng = np.random.default_rng(0)
    phen = np.vstack([np.full((1, 6), 0.5), rng.uniform(0, 1, (NUM_SAMPLES - 1, 6))])
    with torch.no_grad():
        p = torch.as_tensor(phen, dtype=m.template_vertices.dtype)
        empty = torch.zeros((len(phen), 0), dtype=p.dtype)
        coeffs = m._get_phenotype_blendshape_coefficients(p, empty, empty)
        verts = (m.template_vertices + torch.einsum("sk,kvc->svc", coeffs, m.blendshapes)).numpy()
        heads = (m.template_bone_heads
                 + torch.einsum("sk,kjc->sjc", coeffs, m.bone_heads_blendshapes)).numpy()
    faces = m.faces.numpy()
    weights = np.zeros((verts.shape[1], len(names)), dtype=np.float32)
    np.put_along_axis(weights, m.vertex_bone_indices.numpy(),
                      m.vertex_bone_weights.numpy().astype(np.float32), axis=1)
    weights /= weights.sum(axis=1, keepdims=True)

    # Wrist at the origin of every sample, axes from the average hand.
    kp = heads[0]
    frame = canonical_frame(kp[wrist], kp[finger_joints[1, 0]], kp[finger_joints[2, 0]],
                            kp[finger_joints[4, 0]], side)
    origin = heads[:, wrist : wrist + 1]
    verts = (verts - origin) @ frame.T
    heads = (heads - origin) @ frame.T

    source, faces, uv = split_uv_seams(faces, m.face_texture_coordinate_indices.numpy(),
                                       m.texture_coordinates.numpy())
    verts, weights = verts[:, source], weights[source]
    mean, dirs = linear_shape_space(np.concatenate([verts, heads], axis=1), NUM_BETAS)
    nv = verts.shape[1]
    tips = fingertip_vertices(mean[:nv], weights, finger_joints, mean[nv:])
    return HandModel(
        name="anny",
        side=side,
        v_template=mean[:nv],
        shapedirs=dirs[:nv],
        j_template=mean[nv:],
        j_shapedirs=dirs[nv:],
        faces=faces,
        uvs=pack_uvs_square(uv),
        weights=weights,
        parents=np.asarray(m.bone_parents, dtype=np.int32),
        joint_names=tuple(names),
        finger_joints=finger_joints,
        tip_vertices=tips,
        wrist_joint=wrist,
        keypoint_offsets=keypoint_offsets(side),
    )


def keypoint_offsets(side: str) -> np.ndarray:
    """(21, 3) KEYPOINT_OFFSETS_MM for one side, metres (the left hand's x mirrored)."""
    return KEYPOINT_OFFSETS_MM / 1000 * ([1, 1, 1] if side == "right" else [-1, 1, 1])
