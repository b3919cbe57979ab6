"""The joint fit over time (pose/temporal.py) on a short clip of exact skeleton motion seen
through noisy detections: steadier and nearer the truth than the per-frame fit, lost frames
filled and flagged, the recording's ends left lost, and the flag kept by a session file; fast
taps kept by the robust motion prior; world landmarks turned onto the fitted palm; filled
frames neither refined nor counted as tracked."""

import numpy as np
from scipy.spatial.transform import Rotation

from vrmi.evaluate import pa_mpjpe
from vrmi.hand import lbs
from vrmi.hand.articulation import NUM_PARAMS, build_articulation
from vrmi.pose.detector import Detection
from vrmi.pose.fit import PoseFitter, palm_aligned
from vrmi.pose.temporal import TemporalWeights, _band_solve, fit_sequence, gaps_to_fill
from vrmi.pose.tracking import FrameTracker

K = np.array([[560.0, 0, 320], [0, 560.0, 240], [0, 0, 1]])
FPS = 30.0


def _clip(art, n):
    """(N, P) a hand closing its fingers while turning and drifting."""
    t = np.arange(n) / FPS
    p = np.zeros((n, NUM_PARAMS))
    p[:, 0:3] = np.stack([0.2 * np.sin(2 * t), 0.3 * np.sin(1.3 * t), np.full(n, np.pi)], axis=1)
    p[:, 3:6] = np.stack([0.02 * np.sin(1.5 * t), 0.05 + 0.01 * t, 0.45 + 0.02 * np.sin(t)], axis=1)
    grip = 0.5 - 0.5 * np.cos(2 * np.pi * 0.8 * t)
    p[:, 6:] = art.lower[6:] + (0.2 + 0.4 * grip[:, None]) * (art.upper[6:] - art.lower[6:])
    return t, art.clip(p)


def _jitter_mm(fitter, params):
    kp = fitter.keypoints_camera(params)
    return 1000 * float(np.median(np.linalg.norm(kp[:-2] - 2 * kp[1:-1] + kp[2:], axis=-1)))


def _error_mm(fitter, params, truth):
    return 1000 * float(np.mean(np.linalg.norm(fitter.keypoints_camera(params) - truth, axis=-1)))


def _seen(fitter, times, true, seed, lost=()):
    """Noisy detections of the true motion (NaN in the lost frames) and the per-frame fit of
    them, unsmoothed: (kp2d, world, per_frame)."""
    true_kp = fitter.keypoints_camera(true)
    rng = np.random.default_rng(seed)
    kp2d = lbs.project(true_kp, K) + rng.normal(0, 1.5, (len(times), 21, 2))
    world = true_kp - true_kp[:, :1] + rng.normal(0, 0.004, true_kp.shape)
    kp2d[list(lost)], world[list(lost)] = np.nan, np.nan
    tracker = FrameTracker(fitter, None)
    per_frame = np.full_like(true, np.nan)
    for i in range(len(times)):
        if i in lost:
            tracker.lost()
        else:
            per_frame[i] = tracker.step(Detection(kp2d[i], world[i], "right", 1.0), times[i])
    return kp2d, world, per_frame


def test_joint_fit_is_steadier_and_nearer_the_truth_and_fills_gaps(right_hand):
    art = build_articulation(right_hand)
    fitter = PoseFitter(right_hand, art, right_hand.mean_shape(), K)
    times, true = _clip(art, 36)
    true_kp = fitter.keypoints_camera(true)
    # two lost at the start (stay lost), three in the middle (filled)
    kp2d, world, per_frame = _seen(fitter, times, true, 7, lost=(0, 1, 17, 18, 19))
    lost = np.isnan(kp2d).all(axis=(1, 2))

    fit = fit_sequence(fitter, times, kp2d, world, per_frame, TemporalWeights())

    assert list(np.flatnonzero(fit.filled)) == [17, 18, 19]
    assert np.isnan(fit.params[:2]).all() and np.isfinite(fit.params[2:]).all()
    assert np.all(fit.params[2:] >= art.lower - 1e-12) and np.all(fit.params[2:] <= art.upper + 1e-12)
    run = slice(2, 17)  # a stretch the per-frame fit saw whole
    assert _jitter_mm(fitter, fit.params[run]) < 0.5 * _jitter_mm(fitter, per_frame[run])
    seen = ~lost
    assert _error_mm(fitter, fit.params[seen], true_kp[seen]) < \
        0.9 * _error_mm(fitter, per_frame[seen], true_kp[seen])
    # The filled frames follow the motion within a few millimetres.
    assert _error_mm(fitter, fit.params[17:20], true_kp[17:20]) < 8.0


def test_world_landmarks_turned_away_from_the_hand_shape_the_fingers_not_its_orientation(right_hand):
    # MediaPipe's world landmarks get the hand's orientation wrong (by ~30 degrees at a 30-degree
    # view); turned onto the fitted palm, how they are turned no longer matters.
    art = build_articulation(right_hand)
    fitter = PoseFitter(right_hand, art, right_hand.mean_shape(), K)
    times, true = _clip(art, 24)
    true_kp = fitter.keypoints_camera(true)
    kp2d, world, per_frame = _seen(fitter, times, true, 3)
    turned = world @ Rotation.from_euler("y", 30, degrees=True).as_matrix().T

    def pa_mm(world_seen, aligned):  # the hand's shape, after a similarity alignment per frame
        weights = TemporalWeights(world_palm_aligned=aligned)
        fit = fit_sequence(fitter, times, kp2d, world_seen, per_frame, weights).params
        return 1000 * pa_mpjpe(fitter.keypoints_camera(fit), true_kp)

    assert abs(pa_mm(turned, True) - pa_mm(world, True)) < 0.05
    assert pa_mm(turned, True) < 0.75 * pa_mm(turned, False)


def test_palm_aligned_turns_the_landmarks_onto_the_palm_about_the_wrist():
    rng = np.random.default_rng(0)
    world = rng.normal(0, 0.03, (21, 3))
    world -= world[0]
    turn = Rotation.from_rotvec([0.3, -0.5, 0.2])
    assert np.allclose(palm_aligned(world, turn.apply(world)), turn.apply(world), atol=1e-12)
    # A batch of frames at once is each frame on its own, to the bit (the joint fit's poses).
    worlds = rng.normal(0, 0.03, (7, 21, 3))
    posed = rng.normal(0, 0.03, (7, 21, 3))
    assert np.array_equal(palm_aligned(worlds, posed),
                          np.stack([palm_aligned(w, p) for w, p in zip(worlds, posed)]))


def test_the_banded_solve_solves_and_refuses_a_matrix_not_positive_definite():
    rng = np.random.default_rng(1)
    for n, w in ((7, 84), (50, 9), (203, 12), (3, 3)):  # rows beyond the band, and not
        a = rng.normal(size=(n, n))
        dense = a @ a.T + n * np.eye(n)
        dense[np.abs(np.subtract.outer(np.arange(n), np.arange(n))) >= w] = 0.0
        dense += n * np.eye(n)  # still positive definite once cut to the band
        band = np.zeros((n, w))
        for d in range(min(w, n)):
            band[d:, d] = np.diagonal(dense, -d)
        b = rng.normal(size=n)
        assert np.allclose(_band_solve(band, b), np.linalg.solve(dense, b), atol=1e-10)
        band[n // 2, 0] = -1.0
        assert _band_solve(band, b) is None


def test_only_gaps_between_seen_frames_within_the_limit_are_filled():
    times = np.arange(12) / 10.0
    seen = np.array([0, 1, 1, 0, 0, 1, 0, 0, 0, 0, 0, 1], dtype=bool)
    fill = gaps_to_fill(times, seen, max_gap_s=0.5)
    assert list(np.flatnonzero(fill)) == [3, 4]


def test_a_filled_frame_survives_a_session_file_and_old_messages_read_as_seen(tmp_path, right_hand):
    from vrmi.recording import codec

    frame = codec.frame_from_json({"index": 3, "time_s": 0.1, "tracked": True, "confidence": 0.0,
                                   "quats": np.tile([0, 0, 0, 1.0], (right_hand.num_joints, 1)).tolist(),
                                   "translation": [0, 0, 0.4], "keypoints2d": None, "filled": True},
                                  right_hand.num_joints)
    assert frame.filled
    again = codec.frame_from_json(codec.frame_to_json(frame, right_hand.num_joints), right_hand.num_joints)
    assert again.filled
    old = codec.frame_to_json(frame, right_hand.num_joints)
    del old["filled"]
    assert not codec.frame_from_json(old, right_hand.num_joints).filled


def _taps(art, n):
    """(N, P) the fingers closing and opening at 2.5 Hz (a tapping test's pace), the hand still."""
    t = np.arange(n) / FPS
    p = np.zeros((n, NUM_PARAMS))
    p[:, 0:3] = [0.0, 0.0, np.pi]
    p[:, 3:6] = [0.0, 0.05, 0.45]
    grip = 0.5 - 0.5 * np.cos(2 * np.pi * 2.5 * t)
    p[:, 6:] = art.lower[6:] + (0.15 + 0.55 * grip[:, None]) * (art.upper[6:] - art.lower[6:])
    return t, art.clip(p)


def test_the_robust_motion_prior_keeps_fast_taps_the_gaussian_one_flattens(right_hand):
    """A 2.5 Hz tap's reversal is a large, rare acceleration, jitter a small one everywhere:
    under the Cauchy loss the taps keep their amplitude (the Gaussian prior of the same weight
    cuts it), and the jitter still falls well below the per-frame fit's."""
    art = build_articulation(right_hand)
    fitter = PoseFitter(right_hand, art, right_hand.mean_shape(), K)
    times, true = _taps(art, 30)
    kp2d, world, per_frame = _seen(fitter, times, true, 3)
    robust = fit_sequence(fitter, times, kp2d, world, per_frame, TemporalWeights()).params
    gaussian = fit_sequence(fitter, times, kp2d, world, per_frame,
                            TemporalWeights(accel_robust=0.0)).params

    def amplitude_mm(params):  # the index tip's swing relative to the wrist
        kp = fitter.keypoints_camera(params)
        tip = kp[:, 8] - kp[:, 0]
        return 1000 * float(np.linalg.norm(tip.max(0) - tip.min(0)))

    truth = amplitude_mm(true)
    assert abs(amplitude_mm(robust) - truth) < 0.5 * abs(amplitude_mm(gaussian) - truth)
    assert abs(amplitude_mm(robust) - truth) < 0.15 * truth
    assert _jitter_mm(fitter, robust) < 0.7 * _jitter_mm(fitter, per_frame)


def test_refine_track_neither_refines_nor_offers_a_filled_frame(right_hand):
    """A filled frame has no detection: no image evidence of the hand to refine it on, nor to
    take its texture from."""
    from vrmi.pose.refine import refine_track
    from vrmi.records import PoseFrame

    rest = right_hand.rest(right_hand.mean_shape())
    quats = np.tile([0, 0, 0, 1.0], (right_hand.num_joints, 1))
    frames = [PoseFrame(i, i / FPS, True, 0.0 if i == 2 else 0.9, quats, np.array([0, 0, 0.45]),
                        filled=i == 2) for i in range(4)]
    images = [np.zeros((480, 640, 3), np.uint8) for _ in frames]
    asked = []
    refined, count = refine_track(right_hand, rest, K, images, frames,
                                  build_articulation(right_hand).moving_joints, every=2,
                                  also=lambda f, image: asked.append(f.index) is not None)
    assert asked == [0, 1, 3]
    assert refined[2].filled and np.array_equal(refined[2].quats, quats)


def test_evaluate_does_not_count_a_filled_frame_as_tracked(tmp_path, right_hand):
    from vrmi.evaluate import evaluate
    from vrmi.evaluate.metrics import session_keypoints
    from vrmi.recording import SessionWriter, open_session
    from vrmi.records import Intrinsics, PoseFrame, SessionHeader

    header = SessionHeader("anny", "right", np.zeros(right_hand.num_betas), 1.0, "model-average",
                           right_hand.joint_names, right_hand.parents,
                           Intrinsics(560, 560, 320, 240, 640, 480), 30.0)
    quats = np.tile([0, 0, 0, 1.0], (right_hand.num_joints, 1))
    with SessionWriter(tmp_path / "s.mcap", header) as w:
        for i in range(6):
            seen = i != 0
            w.write_pose(PoseFrame(i, i / FPS, seen, 0.9 if seen else 0.0, quats if seen else None,
                                   np.array([0, 0, 0.45]) if seen else None, filled=i == 4))
    session = open_session(tmp_path / "s.mcap")
    kp3d, kp2d = session_keypoints(session)
    np.savez(tmp_path / "truth.npz", times=np.arange(6) / FPS, keypoints3d=np.nan_to_num(kp3d),
             keypoints2d=np.nan_to_num(kp2d))
    ev = evaluate(session, tmp_path)
    assert ev["frames_tracked_ratio"] == 4 / 6 and ev["frames_filled_ratio"] == 1 / 6
    assert ev["mpjpe_mm"] < 1e-6
