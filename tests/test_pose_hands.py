"""Both hands (pose/hands.py, pose.track): detections split into two hands over time by
continuity and side; on real photos made two-handed, both found and fitted, each against
its own annotated keypoints; a one-hand photo still gives one hand.

The two-hand images are composed by the test: a real annotated photo (FreiHAND, OneHand10K
from the shared test data) beside its mirror image, a hand and its other-side twin, whose
keypoints are the photo's mirrored. Nothing was tuned on them."""

import itertools
import json

import cv2
import numpy as np
import pytest

from conftest import shared_testdata
from vrmi.capture import FrameSource, open_source
from vrmi.errors import VrmiError
from vrmi.hand import lbs
from vrmi.pose import TrackOptions, track
from vrmi.pose.detector import Detection, HandDetector
from vrmi.pose.fit import PoseFitter
from vrmi.pose.hands import distinct, other_side_only, split_tracks


def _hand(x: float, side: str, score: float = 0.9) -> Detection:
    """A 100 px wide hand centred at (x, 200)."""
    kp = np.stack([np.linspace(x - 50, x + 50, 21), np.linspace(150, 250, 21)], axis=1)
    return Detection(kp, np.zeros((21, 3)), side, score)


def test_hands_are_told_apart_by_continuity_and_side():
    times = np.arange(8) / 30
    found = [
        [_hand(100, "right")],  # one hand alone: the first hand, whatever comes later
        [_hand(104, "left")],  # its label flips for a frame: still the first hand
        [_hand(300, "left"), _hand(108, "right")],  # a second hand, listed first
        [_hand(112, "right"), _hand(296, "left")],
        [_hand(292, "right")],  # the second alone, mislabelled: it stays the second
        [],
        [_hand(116, "right"), _hand(112, "right", 0.5)],  # one hand found twice
        [_hand(288, "left"), _hand(120, "right")],
    ]
    first, second = split_tracks(times, [distinct(f) for f in found])
    assert [None if d is None else d.keypoints2d[10, 0] for d in first] == \
        [100, 104, 108, 112, None, None, 116, 120]
    assert [None if d is None else d.keypoints2d[10, 0] for d in second] == \
        [None, None, 300, 296, 292, None, None, 288]


def test_a_second_hand_seen_in_too_few_frames_is_dropped_and_one_hand_is_one():
    times = np.arange(10) / 30
    found = [[_hand(100 + i, "right")] for i in range(10)]
    assert len(split_tracks(times, found)) == 1
    found[4] = [_hand(104, "right"), _hand(400, "left")]  # a false find, one frame
    assert len(split_tracks(times, found)) == 1
    assert split_tracks(times, [[] for _ in range(3)]) == []


def _annotated():
    """(name, image, keypoints (21, 2), visible (21,), box px) of each real annotated photo."""
    for folder, name in (("mmpose_freihand", "test_freihand.json"),
                         ("mmpose_onehand10k", "test_onehand10k.json")):
        path = shared_testdata("hands", folder, name)
        doc = json.loads(path.read_text())
        files = {im["id"]: im["file_name"] for im in doc["images"]}
        for a in doc["annotations"]:
            kp = np.array(a["keypoints"], dtype=float).reshape(21, 3)
            image = cv2.imread(str(path.parent / files[a["image_id"]]))
            yield files[a["image_id"]], image, kp[:, :2], kp[:, 2] > 0, max(a["bbox"][2:])


def _composite(image, kp):
    """The photo and its mirror side by side, and the keypoints of the two hands."""
    w = image.shape[1]
    mirrored = kp.copy()
    mirrored[:, 0] = 2 * w - 1 - kp[:, 0]  # pixel centres: column c goes to 2w - 1 - c
    return np.hstack([image, image[:, ::-1]]), (kp, mirrored)


def _fitted_error(t, truth, visible, box):
    """The fitted hand's keypoints projected, against truth: mean px / the hand's box."""
    K = t.header.intrinsics.K
    proj = lbs.project(PoseFitter(t.model, t.articulation, t.shape, K).keypoints_camera(t.params[0]), K)
    return float(np.linalg.norm(proj - truth, axis=1)[visible].mean() / box)


def test_both_hands_of_a_real_two_hand_image_are_found_and_fitted(tmp_path):
    both, errors = 0, []
    with HandDetector(video=False, max_hands=2) as mediapipe:
        for name, image, kp, visible, box in _annotated():
            composite, truths = _composite(image, kp)
            path = tmp_path / f"two-{name}.png"
            cv2.imwrite(str(path), composite)
            seen = len(distinct(mediapipe.detect_hands(composite)))
            try:
                t = track(open_source(str(path)))
            except VrmiError:
                assert seen == 0, name
                continue
            hands = [t] if t.second is None else [t, t.second]
            assert len(hands) == seen, f"{name}: MediaPipe saw {seen} hands, vrmi fitted {len(hands)}"
            if len(hands) < 2:
                continue
            both += 1
            assert {h.header.side for h in hands} == {"left", "right"}, name
            for h in hands:
                # Which half the hand is in names its truth: the photo's or the mirror's.
                truth = truths[int(h.frames[0].keypoints2d[:, 0].mean() >= image.shape[1])]
                errors.append(_fitted_error(h, truth, visible, box))
    # 6 of the 12 composites show MediaPipe both hands (in the others the hands are half the
    # size they are alone, and it misses one or both).
    assert both >= 4, both
    assert max(errors) < 0.15 and np.mean(errors) < 0.09, np.round(errors, 3)


def test_a_one_hand_photo_gives_one_hand(tmp_path):
    found = 0
    for name, image, *_ in _annotated():
        cv2.imwrite(str(tmp_path / name), image)
        try:
            t = track(open_source(str(tmp_path / name)))
        except VrmiError:
            continue
        found += 1
        assert t.second is None, name
    assert found >= 8, found  # 10 of the 12 photos show MediaPipe their hand


def test_a_second_hand_of_the_same_side_in_a_still_image_is_not_kept():
    """A FreiHAND crop of one right hand that MediaPipe finds twice, both "right" (0.97, 0.86):
    one hand; a real photo beside its mirror image (a right and a left): two."""
    photo = shared_testdata("hands", "freihand_eval_handmesh", "3891_img.jpg")
    with HandDetector(video=False, max_hands=2) as d:
        raw = distinct(d.detect_hands(cv2.imread(str(photo))))
    assert len(raw) == 2 and raw[0].side == raw[1].side  # what MediaPipe says of it
    assert len(other_side_only(raw)) == 1
    assert track(open_source(str(photo))).second is None
    image = cv2.imread(str(shared_testdata("hands", "mmpose_onehand10k", "1402.jpg")))
    with HandDetector(video=False, max_hands=2) as d:
        found = distinct(d.detect_hands(np.concatenate([image, image[:, ::-1]], 1)))
    assert len(found) == 2 and len(other_side_only(found)) == 2


def two_hand_video(path):
    """A 40-frame video (composed here) of a real photo's hand, alone for 20 frames, then
    joined by its mirror twin; path."""
    image = cv2.imread(str(shared_testdata("hands", "mmpose_onehand10k", "1402.jpg")))
    blank = np.full_like(image, image.reshape(-1, 3).mean(0).astype(np.uint8))
    two = np.hstack([image, image[:, ::-1]])
    h, w = two.shape[:2]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30, (w, h))
    for i in range(40):
        out.write(two if i >= 20 else np.hstack([image, blank]))
    out.release()
    return path


def test_a_second_hand_entering_a_video_is_tracked_from_when_it_came(tmp_path):
    path = two_hand_video(tmp_path / "two.mp4")
    t = track(open_source(str(path)), TrackOptions())
    assert t.second is not None
    assert all(f.tracked for f in t.frames)
    assert [f.tracked for f in t.second.frames] == [i >= 20 for i in range(40)]
    assert t.header.side != t.second.header.side
    one = track(open_source(str(path)), TrackOptions(hands=1))
    assert one.second is None and all(f.tracked for f in one.frames)


def test_hands_is_one_or_two(tmp_path):
    with pytest.raises(VrmiError, match="hands: 3"):
        track(open_source(str(shared_testdata("hands", "mmpose_onehand10k", "9.jpg"))),
              TrackOptions(hands=3))


def test_a_two_hand_video_makes_a_two_hand_session(tmp_path, capsys):
    """vrmi process stores the second hand and says so; --hands 1 keeps to one."""
    from vrmi.cli import main
    from vrmi.recording import open_session

    video = two_hand_video(tmp_path / "two.mp4")
    assert main(["process", str(video), "-o", str(tmp_path / "s.mcap"), "--no-texture",
                 "--report", str(tmp_path / "r.json")]) == 0
    s = open_session(tmp_path / "s.mcap")
    assert s.second is not None and {s.header.side, s.second.header.side} == {"left", "right"}
    assert s.tracked.all() and s.second.tracked.tolist() == [i >= 20 for i in range(40)]
    assert s.second.angles is not None and s.second.angles.stored.all()
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["second_hand"]["frames_tracked"] == 20
    assert report["second_hand"]["reprojection_px_mean"] < 4
    assert f"and the {s.second.header.side} hand: 20 frames tracked" in capsys.readouterr().out
    assert main(["process", str(video), "-o", str(tmp_path / "one.mcap"), "--no-texture",
                 "--hands", "1"]) == 0
    assert open_session(tmp_path / "one.mcap").second is None


def _first_frames(path, n: int) -> FrameSource:
    """The first n frames of a video."""
    source = open_source(str(path))
    return FrameSource(source.name, itertools.islice(iter(source), n), source.width, source.height,
                       source.fps, n)


def test_one_hand_in_a_real_video_is_tracked_as_before():
    """The search for a second hand leaves a one-hand video's poses as they were with room
    for one hand only (the same detector runs on every frame)."""
    video = shared_testdata("video", "mediapipe_samples", "hand_landmarker_test_video.mp4")
    two = track(_first_frames(video, 45), TrackOptions(hands=2))
    one = track(_first_frames(video, 45), TrackOptions(hands=1))
    assert two.second is None
    assert np.array_equal(two.params, one.params, equal_nan=True)
    assert np.isfinite(two.params[:, 0]).sum() >= 40
