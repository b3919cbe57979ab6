"""The joint fit over time (pose/temporal.py) on a short clip of exact skeleton motion seen
through noisy detections: steadier and nearer the truth than the per-frame fit, lost frames
filled and flagged, the recording's ends left lost, and the flag kept by a session file."""

import numpy as np

from vrmi.hand import lbs
from vrmi.hand.articulation import NUM_PARAMS, build_articulation
from vrmi.pose.detector import Detection
from vrmi.pose.fit import PoseFitter
from vrmi.pose.temporal import TemporalWeights, fit_sequence, gaps_to_fill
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


def test_joint_fit_is_steadier_and_nearer_the_truth_and_fills_gaps(right_hand):
    art = build_articulation(right_hand)
    fitter = PoseFitter(right_hand, art, right_hand.mean_shape(), K)
    times, true = _clip(art, 36)
    true_kp = fitter.keypoints_camera(true)
    rng = np.random.default_rng(7)
    kp2d = lbs.project(true_kp, K) + rng.normal(0, 1.5, (len(times), 21, 2))
    world = true_kp - true_kp[:, :1] + rng.normal(0, 0.004, true_kp.shape)
    lost = np.zeros(len(times), dtype=bool)
    lost[[0, 1, 17, 18, 19]] = True  # two at the start (stay lost), three in the middle (filled)
    kp2d[lost], world[lost] = np.nan, np.nan
    tracker = FrameTracker(fitter, None)  # the per-frame fit, unsmoothed
    per_frame = np.full_like(true, np.nan)
    for i in range(len(times)):
        if lost[i]:
            tracker.lost()
        else:
            per_frame[i] = tracker.step(Detection(kp2d[i], world[i], "right", 1.0), times[i])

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
