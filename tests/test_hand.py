import numpy as np
import pytest

from vrmi.hand import HandModel, HandShape, lbs
from vrmi.hand.articulation import NUM_PARAMS, build_articulation


def test_model_arrays_are_consistent(right_hand):
    m = right_hand
    v, j = m.v_template.shape[0], m.num_joints
    assert m.v_template.shape == (v, 3) and m.shapedirs.shape[:2] == (v, 3)
    assert m.faces.min() >= 0 and m.faces.max() < v
    assert m.weights.shape == (v, j)
    np.testing.assert_allclose(m.weights.sum(1), 1, atol=1e-5)
    assert all(p < i for i, p in enumerate(m.parents))
    assert m.uvs.min() >= 0 and m.uvs.max() <= 1


def test_uvs_fill_the_texture_square(right_hand):
    extent = right_hand.uvs.max(0) - right_hand.uvs.min(0)
    assert extent.max() > 0.95 and extent.min() > 0.85


def test_faces_wind_outwards(right_hand):
    v, f = right_hand.v_template, right_hand.faces
    tri = v[f]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    # Signed volume of a closed-ish outward-wound surface is positive.
    assert np.einsum("fc,fc->f", normal, tri.mean(1)).sum() > 0


def test_model_frame_thumb_and_fingers(right_hand, left_hand):
    for model, thumb_sign in ((right_hand, -1), (left_hand, 1)):
        kp = model.rest(model.mean_shape()).keypoints
        assert np.allclose(kp[0], model.keypoint_offsets[0], atol=1e-9) or kp[0][1] > 0
        assert kp[12][1] > 0.1  # middle tip along +y, > 10 cm from the wrist
        assert np.sign(kp[4][0] - kp[12][0]) == thumb_sign


def test_identity_pose_is_rest_and_translation_adds(right_hand):
    rest = right_hand.rest(right_hand.mean_shape())
    q = np.tile([0, 0, 0, 1.0], (right_hand.num_joints, 1))
    v, kp = right_hand.pose(rest, q, np.array([0.1, -0.2, 0.5]))
    np.testing.assert_allclose(v, rest.vertices + [0.1, -0.2, 0.5], atol=1e-6)
    np.testing.assert_allclose(kp, rest.keypoints + [0.1, -0.2, 0.5], atol=1e-9)


def test_rotating_one_joint_moves_only_what_it_weights(right_hand):
    m = right_hand
    rest = m.rest(m.mean_shape())
    j = m.finger_joints[2, 1]  # middle PIP
    q = np.tile([0, 0, 0, 1.0], (m.num_joints, 1))
    q[j] = [np.sin(0.4), 0, 0, np.cos(0.4)]
    v, kp = m.pose(rest, q)
    descendants = {j}
    for i, p in enumerate(m.parents):
        if p in descendants:
            descendants.add(i)
    influenced = m.weights[:, sorted(descendants)].sum(1) > 1e-6
    moved = np.linalg.norm(v - rest.vertices, axis=1) > 1e-6  # float32 weights: 10 nm noise
    assert moved.any() and not (moved & ~influenced).any()
    # A vertex weighted only to the joint's subtree moves rigidly about the joint's centre.
    full = np.flatnonzero(m.weights[:, sorted(descendants)].sum(1) > 0.9999)[0]
    r = lbs.quat_to_rotmat(q[j])
    np.testing.assert_allclose(v[full], r @ (rest.vertices[full] - rest.joints[j]) + rest.joints[j],
                               atol=1e-6)
    assert np.linalg.norm(kp[12] - rest.keypoints[12]) > 0.005 and np.allclose(kp[8], rest.keypoints[8])


def test_shape_changes_proportions_and_length_is_pinned(right_hand):
    m = right_hand
    a = m.with_length(m.mean_shape(), 0.19)
    b = m.with_length(HandShape(np.eye(m.num_betas)[0] * 2), 0.19)
    assert m.hand_length(a) == pytest.approx(0.19) and m.hand_length(b) == pytest.approx(0.19)
    assert np.abs(m.rest(a).vertices - m.rest(b).vertices).max() > 0.002


def test_cache_round_trip(right_hand):
    again = HandModel.from_arrays(right_hand.to_arrays())
    np.testing.assert_array_equal(again.v_template, right_hand.v_template)
    assert again.joint_names == right_hand.joint_names and again.side == "right"


def test_posing_is_numpy_only_and_batched(right_hand):
    art = build_articulation(right_hand)
    rest = right_hand.rest(right_hand.mean_shape())
    params = np.random.default_rng(0).uniform(art.lower.clip(-1, 1), art.upper.clip(-1, 1), (5, NUM_PARAMS))
    batched = right_hand.keypoints(rest, art.local_rotmats(params))
    one = right_hand.keypoints(rest, art.local_rotmats(params[3]))
    np.testing.assert_allclose(batched[3], one, atol=1e-12)


def test_flexion_bends_towards_the_palm(right_hand, left_hand):
    for m in (right_hand, left_hand):
        art = build_articulation(m)
        rest = m.rest(m.mean_shape())
        p = np.zeros(NUM_PARAMS)
        p[6 + 6 + 4 * 1 + 0] = 1.2  # middle MCP flexion
        kp = m.keypoints(rest, art.local_rotmats(p))
        assert kp[12, 2] < rest.keypoints[12, 2] - 0.03  # palm faces -z
        assert len(art.moving_joints) == 16


def test_articulation_limits_and_quats(right_hand):
    art = build_articulation(right_hand)
    p = art.clip(np.full(NUM_PARAMS, 10.0))
    assert np.all(p[6:] <= art.upper[6:]) and np.all(p[6:] < 2.1)
    q = art.quats(p)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1, atol=1e-9)
    np.testing.assert_allclose(lbs.quat_to_rotmat(q), art.local_rotmats(p), atol=1e-9)
