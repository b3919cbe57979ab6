import json
import subprocess

import cv2
import numpy as np
import pytest

from vrmi.capture import DEFAULT_HFOV_DEG, default_intrinsics, load_intrinsics, open_source
from vrmi.errors import VrmiError


def test_default_field_of_view_is_said():
    intr = default_intrinsics(640, 480)
    assert intr.source == "default-fov"
    assert np.degrees(2 * np.arctan(320 / intr.fx)) == pytest.approx(DEFAULT_HFOV_DEG)


def test_intrinsics_forms_and_rescaling(tmp_path):
    a = tmp_path / "a.json"
    a.write_text(json.dumps({"fx": 500, "fy": 510, "cx": 320, "cy": 240, "width": 640, "height": 480}))
    intr = load_intrinsics(a, 1280, 960)
    assert (intr.fx, intr.fy, intr.cx, intr.cy, intr.source) == (1000, 1020, 640, 480, "file")
    b = tmp_path / "b.json"
    b.write_text(json.dumps({"K": [[600, 0, 300], [0, 600, 200], [0, 0, 1]]}))
    assert load_intrinsics(b, 640, 480).K[0, 2] == 300


@pytest.mark.parametrize("content, cause", [
    ("{not json", "not JSON"),
    (json.dumps({"fx": 500}), "need fx, fy, cx, cy"),
    (json.dumps({"fx": -5, "fy": 5, "cx": 1, "cy": 1}), "must be positive"),
    (json.dumps({"fx": 5, "fy": 5, "cx": 9000, "cy": 1}), "principal point"),
])
def test_bad_intrinsics_name_the_file_and_cause(tmp_path, content, cause):
    p = tmp_path / "k.json"
    p.write_text(content)
    with pytest.raises(VrmiError, match=cause) as e:
        load_intrinsics(p, 640, 480)
    assert str(p) in str(e.value)


def _write_video(path, n=5, size=(64, 48)):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, size)
    for i in range(n):
        w.write(np.full((size[1], size[0], 3), 20 * i, np.uint8))
    w.release()


def test_video_folder_and_image_sources(tmp_path):
    _write_video(tmp_path / "v.mp4")
    src = open_source(tmp_path / "v.mp4")
    frames = list(src)
    assert (src.width, src.height, src.fps) == (64, 48, 10) and len(frames) == 5
    assert frames[3].time_s == pytest.approx(0.3)
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"{i:02d}.png"), np.full((30, 40, 3), i, np.uint8))
    src = open_source(folder)
    assert src.fps == 0 and [f.image[0, 0, 0] for f in src] == [0, 1, 2]
    assert len(list(open_source(folder / "01.png"))) == 1


def test_a_variable_rate_video_keeps_its_frames_times(tmp_path):
    """A recording whose frames are not evenly spaced (a browser's MediaRecorder WebM): each
    frame's time is the container's, not index / fps. Made with FFmpeg: 30 fps with a 0.2 s
    pause after the first second."""
    path = tmp_path / "vfr.webm"
    subprocess.run(["ffmpeg", "-v", "error", "-f", "lavfi", "-i",
                    "testsrc=size=160x120:rate=30:duration=2", "-vf",
                    "setpts='if(gte(N,30),N/30/TB+0.2/TB,N/30/TB)'", "-fps_mode", "passthrough",
                    "-c:v", "libvpx", "-b:v", "200k", str(path)], check=True)
    times = [f.time_s for f in open_source(path)]
    assert len(times) == 60 and times[0] == 0.0
    assert times[29] == pytest.approx(29 / 30, abs=0.002)
    assert times[30] == pytest.approx(1.2, abs=0.002)  # index / fps would say 1.0
    assert all(b > a for a, b in zip(times, times[1:], strict=False))


def test_bad_sources(tmp_path):
    (tmp_path / "notes.mp4").write_text("this is not a video")
    with pytest.raises(VrmiError, match="not a video"):
        open_source(tmp_path / "notes.mp4")
    with pytest.raises(VrmiError, match="no such file"):
        open_source(tmp_path / "missing.mp4")
    (tmp_path / "empty").mkdir()
    with pytest.raises(VrmiError, match="holds no images"):
        open_source(tmp_path / "empty")


def test_image_folders_play_in_natural_order(tmp_path):
    for i in (10, 2, 1):
        cv2.imwrite(str(tmp_path / f"img{i}.png"), np.full((8, 8, 3), i, np.uint8))
    assert [f.image[0, 0, 0] for f in open_source(tmp_path)] == [1, 2, 10]
