"""The main job end to end, through the real `vrmi` command."""

import json
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from vrmi.recording import open_session


def vrmi(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "vrmi.cli.__main__", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd)


@pytest.fixture(scope="module")
def processed(sample, tmp_path_factory):
    out = tmp_path_factory.mktemp("processed")
    r = vrmi("process", sample / "video.mp4", "-o", out / "s.mcap", "--intrinsics",
             sample / "intrinsics.json", "--hand-length-mm", 182, "--report", out / "report.json")
    assert r.returncode == 0, r.stderr
    return out


def test_process_writes_a_session_and_report(processed, sample):
    report = json.loads((processed / "report.json").read_text())
    assert set(report) >= {"frames", "frames_tracked", "fps", "pose_bytes_per_frame",
                           "reprojection_px_mean", "hand", "scale_source"}
    assert report["hand"] == "right" and report["scale_source"] == "user-hand-length"
    assert report["frames"] == 60 and report["frames_tracked"] >= 54
    assert report["pose_bytes_per_frame"] <= 100
    assert report["reprojection_px_mean"] < 4.0
    s = open_session(processed / "s.mcap")
    assert len(s) == 60 and s.header.side == "right" and s.header.intrinsics.fx == 560
    f = s.frame_at(1.0)
    assert f.tracked and f.quats.shape == (21, 4) and f.keypoints2d.shape == (21, 2)
    # The skin texture is fused by default: the palm shows first, then the back.
    (_, meta, png), = s.blobs("/vrmi/texture")
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and meta["coverage"]["total"] > 0.5
    assert report["texture_coverage"]["total"] == meta["coverage"]["total"]
    # The texture's key frames are refined themselves, besides every 6th frame (10 of 60).
    keys = [m["index"] for _, m, _ in s.blobs("/vrmi/texture_keyframe")]
    assert len(keys) >= 5 and report["frames_refined"] > 10
    # Each stage's seconds (bench/process.py reads them); the frames refined by two processes.
    stages = ("pose_seconds", "detect_seconds", "refine_seconds", "texture_seconds", "write_seconds")
    assert all(0 < report[k] < report["seconds"] for k in stages), report
    assert report["detect_seconds"] <= report["pose_seconds"] and report["refine_workers"] == 2
    assert sum(report[k] for k in stages) - report["detect_seconds"] <= report["seconds"]


def test_evaluate_against_ground_truth(processed, sample):
    r = vrmi("evaluate", processed / "s.mcap", "--truth", sample, "-o", processed / "ev.json")
    assert r.returncode == 0, r.stderr
    ev = json.loads((processed / "ev.json").read_text())
    assert ev["frames_tracked_ratio"] >= 0.9
    assert ev["pa_mpjpe_mm"] < 12.0 and ev["keypoints2d_px_mean"] < 8.0
    assert ev["mpjpe_mm"] >= ev["pa_mpjpe_mm"]


def test_evaluate_takes_the_true_keypoints_from_the_true_poses(sample, tmp_path):
    """A sample rendered before a recalibration of the keypoint offsets stores keypoints by the
    old ones: evaluate poses the truth by the model as it is now."""
    from vrmi.evaluate.metrics import true_keypoints

    truth = dict(np.load(sample / "truth.npz"))
    kp3d, kp2d = true_keypoints(sample, truth)
    assert np.allclose(kp3d, truth["keypoints3d"], atol=1e-9)
    assert np.allclose(kp2d, truth["keypoints2d"], atol=1e-6)
    old = tmp_path / "old"
    shutil.copytree(sample, old)
    stale = dict(truth, keypoints3d=truth["keypoints3d"] + 0.008, keypoints2d=truth["keypoints2d"] + 9)
    np.savez(old / "truth.npz", **stale)
    again = true_keypoints(old, dict(np.load(old / "truth.npz")))
    assert np.allclose(again[0], kp3d) and np.allclose(again[1], kp2d)


def test_export_glb_json_and_overlay(processed, sample):
    glb, frames, video, sheet = (processed / n for n in ("h.glb", "f.json", "o.mp4", "c.png"))
    assert vrmi("export", processed / "s.mcap", "-o", glb).returncode == 0
    assert glb.read_bytes()[:4] == b"glTF"
    assert vrmi("export", processed / "s.mcap", "--format", "json", "-o", frames).returncode == 0
    doc = json.loads(frames.read_text())
    tracked = [f for f in doc["frames"] if f["tracked"]]
    truth = np.load(sample / "truth.npz")
    i = doc["frames"].index(tracked[0])
    err = np.linalg.norm(np.array(tracked[0]["keypoints2d_px"]) - truth["keypoints2d"][i], axis=1)
    assert err.mean() < 10
    r = vrmi("overlay", processed / "s.mcap", "--input", sample / "video.mp4", "--video", video,
             "--sheet", sheet)
    assert r.returncode == 0, r.stderr
    img = cv2.imread(str(sheet))
    assert img is not None and img.shape[1] == 1280
    assert cv2.VideoCapture(str(video)).get(cv2.CAP_PROP_FRAME_COUNT) == 60


def _one_clear_line(r, *needles):
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    for n in needles:
        assert str(n) in lines[0]


def test_bad_input_gives_one_line_and_no_session(tmp_path):
    notvideo = tmp_path / "clip.mp4"
    notvideo.write_text("hello")
    r = vrmi("process", notvideo, "-o", tmp_path / "s.mcap")
    _one_clear_line(r, notvideo, "not a video")
    assert not (tmp_path / "s.mcap").exists()

    r = vrmi("process", notvideo, "-o", tmp_path / "missing" / "s.mcap")
    _one_clear_line(r, "no such folder")

    nohand = tmp_path / "nohand.mp4"
    w = cv2.VideoWriter(str(nohand), cv2.VideoWriter_fourcc(*"mp4v"), 10, (160, 120))
    for i in range(8):
        w.write(np.full((120, 160, 3), 90 + 5 * i, np.uint8))
    w.release()
    r = vrmi("process", nohand, "-o", tmp_path / "s.mcap")
    _one_clear_line(r, "nohand.mp4", "no hand found")
    assert not list(tmp_path.glob("s.mcap*"))

    bad = tmp_path / "k.json"
    bad.write_text("{}")
    r = vrmi("process", nohand, "-o", tmp_path / "s.mcap", "--intrinsics", bad)
    _one_clear_line(r, "k.json", "bad intrinsics")

    corrupt = tmp_path / "MANO_RIGHT.pkl"
    corrupt.write_bytes(b"\x80\x02garbage")
    r = vrmi("process", nohand, "-o", tmp_path / "s.mcap", "--mano", corrupt)
    _one_clear_line(r, "MANO_RIGHT.pkl")
    assert not list(tmp_path.glob("s.mcap*"))

    r = vrmi("export", tmp_path / "nothing.mcap", "-o", tmp_path / "h.glb")
    _one_clear_line(r, "nothing.mcap")


def test_every_command_has_help():
    for cmd in ("synth", "process", "evaluate", "export", "overlay", "reconstruct"):
        r = vrmi(cmd, "--help")
        assert r.returncode == 0 and "usage: vrmi " + cmd in r.stdout


def test_real_video_is_tracked(tmp_path):
    from conftest import shared_testdata

    video = shared_testdata("video", "mediapipe_samples", "hand_landmarker_test_video.mp4")
    r = vrmi("process", video, "-o", tmp_path / "s.mcap", "--no-texture", "--report", tmp_path / "r.json")
    assert r.returncode == 0, r.stderr
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["frames_tracked"] >= 0.9 * report["frames"]
    assert report["intrinsics_source"] == "default-fov" and report["scale_source"] == "model-average"
    assert report["reprojection_px_mean"] < 4.0


def test_an_overlay_video_cut_off_leaves_no_file(tmp_path):
    from vrmi.render.overlay import write_video

    def frames():
        yield np.zeros((48, 64, 3), np.uint8)
        raise RuntimeError("source died")

    with pytest.raises(RuntimeError):
        write_video(tmp_path / "o.mp4", frames(), 10)
    assert list(tmp_path.iterdir()) == []
