import numpy as np

from vrmi.hand import HandShape, lbs
from vrmi.hand.articulation import NUM_PARAMS, build_articulation
from vrmi.pose.fit import KEYPOINT_SIGMA_2D, FitWeights, PoseFitter, fit_shape, keypoint_weights
from vrmi.pose.smoothing import OneEuroFilter, OneEuroSettings

K = np.array([[560.0, 0, 320], [0, 560.0, 240], [0, 0, 1]])
# Without priors the exact observation is the unique minimum: these tests check the solver.
# Exact keypoints are all alike: MediaPipe's error sigmas do not apply to them.
EXACT = FitWeights(prior=0.0, shape_prior=0.1, keypoint_sigma=None)


def _random_poses(art, n, seed):
    rng = np.random.default_rng(seed)
    p = np.zeros((n, NUM_PARAMS))
    p[:, 6:] = rng.uniform(art.lower[6:] * 0.5, art.upper[6:] * 0.6, (n, NUM_PARAMS - 6))
    p[:, 0:3] = [0, 0, np.pi] + rng.normal(0, 0.3, (n, 3))  # palm roughly to the camera
    p[:, 3:6] = [0, 0.05, 0.45] + rng.normal(0, 0.02, (n, 3))
    return p


def _observations(fitter, params):
    kp = fitter.keypoints_camera(params)
    return lbs.project(kp, K), kp


def test_fit_recovers_an_exact_observation_from_a_cold_start(right_hand):
    art = build_articulation(right_hand)
    fitter = PoseFitter(right_hand, art, right_hand.mean_shape(), K, EXACT)
    for p in _random_poses(art, 5, 1):
        kp2d, kp3d = _observations(fitter, p)
        fit = fitter.fit(kp2d, kp3d)
        assert np.all(fit >= art.lower) and np.all(fit <= art.upper)
        assert fitter.reprojection_px(fit, kp2d).mean() < 0.5
        assert np.linalg.norm(fitter.keypoints_camera(fit) - kp3d, axis=1).mean() < 0.003


def test_tracking_follows_small_motion(right_hand):
    art = build_articulation(right_hand)
    fitter = PoseFitter(right_hand, art, right_hand.mean_shape(), K, EXACT)
    start = _random_poses(art, 1, 2)[0]
    prev = fitter.fit(*_observations(fitter, start))
    for k in range(1, 6):
        p = start.copy()
        p[6:] = art.clip(start + 0.03 * k)[6:]
        kp2d, kp3d = _observations(fitter, p)
        prev = fitter.fit(kp2d, kp3d, init=prev)
        assert fitter.reprojection_px(prev, kp2d).mean() < 1.0


def test_shape_fit_explains_a_non_mean_hand_better(right_hand):
    art = build_articulation(right_hand)
    true_shape = right_hand.with_length(HandShape(np.random.default_rng(3).normal(0, 1, 10)), 0.18)
    truth = PoseFitter(right_hand, art, true_shape, K, EXACT)
    obs = [_observations(truth, p) for p in _random_poses(art, 8, 4)]
    fitter = PoseFitter(right_hand, art, right_hand.with_length(right_hand.mean_shape(), 0.18), K, EXACT)
    before = np.array([fitter.reprojection_px(fitter.fit(a, b), a).mean() for a, b in obs])
    shape, poses = fit_shape(fitter, obs, 0.18)
    after = np.array([fitter.reprojection_px(p, a).mean() for p, (a, _) in zip(poses, obs)])
    assert right_hand.hand_length(shape) == np.float64(right_hand.hand_length(shape))
    assert abs(right_hand.hand_length(shape) - 0.18) < 1e-9
    # Every key frame explained better (this hand lies 4-6 px from what the space reaches).
    assert np.all(after < before) and after.mean() < 0.85 * before.mean()


def test_one_euro_smooths_still_input_and_follows_a_step():
    rng = np.random.default_rng(0)
    f = OneEuroFilter(OneEuroSettings(min_cutoff=1.0, beta=0.05))
    t = np.arange(90) / 30
    x = np.where(t < 1.5, 100.0, 200.0) + rng.normal(0, 2.0, len(t))
    y = np.array([f(ti, np.array([xi]))[0] for ti, xi in zip(t, x)])
    still = slice(10, 40)
    assert np.std(y[still]) < 0.5 * np.std(x[still])
    after = np.flatnonzero(t >= 1.5)
    # No lag spike: within 5 frames of the step the output is within 5 % of it.
    assert abs(y[after[5]] - 200) < 5
    f.reset()
    assert f(10.0, np.array([7.0]))[0] == 7.0


def test_compiled_keypoints_and_jacobian_match_the_numpy_skeleton(right_hand, left_hand):
    from vrmi.pose import solver

    for model in (right_hand, left_hand):
        art = build_articulation(model)
        fitter = PoseFitter(model, art, model.with_length(HandShape(np.full(10, 0.5)), 0.2), K)
        for p in _random_poses(art, 3, 5):
            kp, jac = solver.keypoints_jacobian(p, *fitter._kernel)
            np.testing.assert_allclose(kp, fitter.keypoints_camera(p), atol=1e-12)
            eps = 1e-6
            numeric = np.stack([(fitter.keypoints_camera(p + eps * e) - fitter.keypoints_camera(p - eps * e))
                                / (2 * eps) for e in np.eye(NUM_PARAMS)])
            np.testing.assert_allclose(jac, numeric, atol=1e-7)


def test_reprojection_weights_follow_each_landmarks_trust(right_hand):
    w = keypoint_weights(KEYPOINT_SIGMA_2D)
    assert np.isclose(np.mean(w**2), 1.0)
    assert np.all(keypoint_weights(None) == 1.0)
    # The wrist and the knuckles err furthest on renders: they weigh least.
    assert w[0] < w[[6, 10, 14, 18]].min() and w[[5, 9, 13, 17]].max() < w[[6, 10, 14, 18]].min()
    fitter = PoseFitter(right_hand, build_articulation(right_hand), right_hand.mean_shape(), K,
                        FitWeights(keypoint_sigma=KEYPOINT_SIGMA_2D))
    p = _random_poses(fitter.art, 1, 5)[0]
    kp2d, _ = _observations(fitter, p)
    r, _, _, _ = fitter.frame_terms(p + 0.01, kp2d, None)
    moved = lbs.project(fitter.keypoints_camera(p + 0.01), K) - kp2d
    assert np.allclose(r[:42], (moved * w[:, None]).ravel())


def test_a_wrong_wrist_detection_bends_the_weighted_fit_less(right_hand):
    art = build_articulation(right_hand)
    fitted = {}
    for name, sigma in (("weighted", KEYPOINT_SIGMA_2D), ("uniform", None)):
        fitter = PoseFitter(right_hand, art, right_hand.mean_shape(), K,
                            FitWeights(prior=0.0, keypoint_sigma=sigma))
        p = _random_poses(art, 1, 6)[0]
        kp2d, kp3d = _observations(fitter, p)
        wrong = kp2d.copy()
        wrong[0] += [25.0, -15.0]  # a wrist detection 30 px off
        fit = fitter.fit(wrong, kp3d)
        # How far the fingers' keypoints were dragged from where the image shows them.
        fitted[name] = fitter.reprojection_px(fit, kp2d)[1:].mean()
    assert fitted["weighted"] < 0.8 * fitted["uniform"]
