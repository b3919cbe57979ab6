"""The patient's video beside the model (#17, item 2), in headless Chromium against a real
ClinicServer: a visit holds a processed upload as a job leaves it (the patient's WebM video,
VP9, from the real hand video in the shared test data; the hand model and a recording made
from it, each naming the video as parent). Opened, the page finds the video the recording
came from and shows it beside the hand; its time follows the player's (scrub, frame steps,
the end, speed, play and pause) within a frame; "behind" lays it under the see-through
model, "off" gives the view back. A visit whose recording has no video shows no toggle, and
a video this browser cannot decode says so while the model plays on. Screenshots checked by
their pixels (VRMI_SHOTS=dir keeps them)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa
from PIL import Image

from test_hardening_page import Page, only_reported
from test_web_clinic import clinic  # noqa: F401 (fixture)
from test_web_doctor import pytestmark  # noqa: F401 (skip mark)
from test_web_patient import VIDEO
from test_web_workspace import FRAMES, VIEW, foreground, stored_visit, to_the_visits
from vrmi.clinic import schema, visits
from vrmi.clinic.objects import new_key

FRAME_S = 1 / 30


def webm(out: Path) -> Path:
    """2 s of the real hand video at 30 fps, 320x180, VP9 in WebM (as the page records it)."""
    if not VIDEO.is_file():
        pytest.skip(f"{VIDEO} is missing")
    path = out / "hand.webm"
    subprocess.run(["ffmpeg", "-loglevel", "error", "-y", "-ss", "2.5", "-i", str(VIDEO), "-frames:v",
                    str(FRAMES), "-vf", "fps=30,scale=320:180", "-c:v", "libvpx-vp9", "-b:v", "400k", "-an",
                    str(path)], check=True)
    return path


def frame_times(path: Path) -> list[float]:
    """The video's frame times (s), as its container holds them."""
    out = subprocess.run(["ffprobe", "-v", "error", "-select_streams", "v:0", "-show_entries",
                          "frame=pts_time", "-of", "csv=p=0", str(path)],
                         check=True, capture_output=True, text=True)
    return [float(t) for t in out.stdout.split()]


def with_video(server, visit_id: str, video: bytes) -> str:
    """The visit's model and recording as a job leaves them: made from video, kept as the
    patient's "video" recording, their parent -> the video's recording id."""
    key = new_key()
    info = server.clinic.objects.put(key, video)
    with server.clinic.db.session() as s:
        v = s.get_one(schema.Visit, visit_id)
        vid = visits.add_recording(s, v, "video", "upload", key, info.sha256, info.size, actor="system").id
        s.execute(sa.update(schema.Recording).where(schema.Recording.visit_id == visit_id,
                                                    schema.Recording.kind.in_(("model", "recording")))
                  .values(parent_id=vid))
    return vid


def open_visit(page, patient_id: str) -> dict:
    """The patient's one visit opened (the page starts afresh on it): its recording plays."""
    page.ask(fill={"#patient-search": patient_id})
    page.ask(text="#patients", expect=patient_id)
    page.ask(click="#patients .row")
    page.ask(text="#visits-of", expect=patient_id)
    page.ask(click="#visits .row")
    return page.until(f"s.recordingFrames === {FRAMES} && s.modelLoads === 1 && s.rendered > 20", 60)


def in_step(page, request: dict) -> dict:
    """Acts, then the stats once the video has caught up with the player (paused: within a
    frame of its time)."""
    page.ask(**request)
    return page.until("s.paused && s.videoPaused && Math.abs(s.videoTime - s.playUs / 1e6) < "
                      f"{FRAME_S} && s.videoReady >= 2", 20)


def check_sync(page) -> None:
    s = in_step(page, {"press": "Space"})  # paused: the video too
    assert s["videoPaused"]
    s = in_step(page, {"click": "#scrub"})  # the middle of the bar
    assert 0.3 < s["playUs"] / 1e6 / ((FRAMES - 1) * FRAME_S) < 0.7, s["playUs"]
    first = s["playUs"]
    for _ in range(3):
        s = in_step(page, {"press": "ArrowRight"})
    assert s["playUs"] - first == pytest.approx(3 * FRAME_S * 1e6, abs=FRAME_S * 1e6)
    s = in_step(page, {"press": "End"})
    assert s["playUs"] == pytest.approx((FRAMES - 1) * FRAME_S * 1e6, abs=2)
    s = in_step(page, {"press": "Home"})
    assert s["playUs"] == pytest.approx(0, abs=2) and s["videoTime"] < FRAME_S
    # Playing at half speed: the video plays at about that rate and keeps up with the player.
    page.ask(press="[")
    page.ask(press="Space")
    s = page.until("!s.paused && !s.videoPaused && s.elapsedUs > 300000", 20)
    assert s["speed"] == 0.5 and 0.5 * 0.89 <= s["videoRate"] <= 0.5 * 1.11, s["videoRate"]
    seen = [page.until(f"s.rendered > {s['rendered'] + 3 * k}") for k in range(1, 6)]
    drifts = [abs(t["videoTime"] - t["playUs"] / 1e6) for t in seen]
    assert max(drifts) < 0.3, drifts
    # It plays on its own clock, trimmed, not seeking (which stalls it) frame after frame.
    seeks = [t["videoSeeks"] for t in seen]
    assert seeks[-1] - seeks[0] <= 1, seeks
    s = in_step(page, {"press": "Space"})
    assert s["videoPaused"] and s["paused"]
    page.ask(press="]")


def beside_pixels(path: Path, box) -> None:
    """The video's box holds a picture (not the page's black), the 3D view left of it the hand."""
    rgb = np.asarray(Image.open(path).convert("RGB")).astype(int)
    x, y, w, h = (round(c) for c in box)
    video = rgb[y + h // 4:y + 3 * h // 4, x + 4:x + w - 4]
    assert video.std() > 20 and video.mean() > 30, "no picture in the video's box"
    hand = foreground(path)[:, :x - 2]
    assert hand.sum() > 2000, "no hand drawn beside the video"


def test_video_beside_the_hand_follows_the_player(clinic, tmp_path, right_hand, monkeypatch):  # noqa: F811
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "patient-home"))
    shots = Path(os.environ.get("VRMI_SHOTS", tmp_path))
    shots.mkdir(parents=True, exist_ok=True)
    video = webm(tmp_path)
    times = frame_times(video)
    # The recording's frame i is at i / 30 s from the video's start: so is the video's frame i.
    assert len(times) == FRAMES and times[0] == 0
    assert max(abs(t - i * FRAME_S) for i, t in enumerate(times)) < 0.002
    patients = {}
    for case in ("with-video", "no-video", "bad-video"):
        patients[case], vid = stored_visit(clinic, tmp_path / case, right_hand)
        if case != "no-video":
            with_video(clinic, vid, video.read_bytes() if case == "with-video"
                       else b"\x1a\x45\xdf\xa3" + os.urandom(50_000))  # a WebM's magic, then noise
    page = Page(clinic.base_url + "/")
    try:
        to_the_visits(page)
        s = open_visit(page, patients["with-video"])
        s = page.until("s.videoShown && s.videoReady >= 2", 30)
        assert s["videoMode"] == "beside" and s["videoToggle"] and s["videoError"] is None
        x, y, w, h = s["videoBox"]
        assert x == pytest.approx(0.6 * VIEW[0], abs=2) and w == pytest.approx(0.4 * VIEW[0], abs=2)
        assert y == 0 and h == VIEW[1]
        hx, hy, _ = page.until(f"s.rendered > {s['rendered'] + 10}")["handScreen"]
        assert abs(hx - 0.3 * VIEW[0]) < 0.1 * VIEW[0], "the hand is not framed in the view left of the video"
        # Upright (a phone, a tablet turned): the video under the view; the view keeps to its part.
        s = page.ask(viewport=[480, 800])["stats"]
        s = page.until(f"s.videoBox && s.videoBox[0] === 0 && s.rendered > {s['rendered'] + 5}")
        _, y, w, h = s["videoBox"]
        assert (y, w, h) == (pytest.approx(480, abs=2), 480, pytest.approx(320, abs=2))
        page.ask(viewport=list(VIEW))
        page.until(f"s.videoBox && s.videoBox[0] > 0 && s.rendered > {s['rendered'] + 5}")
        check_sync(page)
        page.ask(click="#panel summary")  # the panel folded: the whole of both in the shot
        s = page.ask(shot=str(shots / "v1-beside.png"))["stats"]
        beside_pixels(shots / "v1-beside.png", s["videoBox"])
        page.ask(click="#panel summary")

        s = page.ask(select={"#video-mode": "behind"})["stats"]
        s = page.until(f"s.videoBox && s.videoBox[2] === {VIEW[0]} && s.rendered > {s['rendered'] + 5}")
        page.ask(shot=str(shots / "v2-behind.png"))
        rgb = np.asarray(Image.open(shots / "v2-behind.png").convert("RGB")).astype(int)
        assert rgb[VIEW[1] // 3:2 * VIEW[1] // 3, : VIEW[0] // 5].std() > 15, "no video behind the hand"
        s = page.ask(select={"#video-mode": "off"})["stats"]
        s = page.until(f"!s.videoShown && s.videoBox === null && s.rendered > {s['rendered'] + 10}")
        assert abs(s["handScreen"][0] - VIEW[0] / 2) < 0.1 * VIEW[0], "the view did not take the window back"

        s = open_visit(page, patients["no-video"])
        s = page.until(f"s.rendered > {s['rendered'] + 10}")
        assert not s["videoToggle"] and s["videoId"] is None and not s["videoShown"]

        open_visit(page, patients["bad-video"])
        s = page.until("s.videoError !== null", 30)
        assert "cannot play" in s["videoError"] or "could not decode" in s["videoError"], s["videoError"]
        page.ask(text="#video-error", expect="patient's video", shot=str(shots / "v3-bad-video.png"))
        err = np.asarray(Image.open(shots / "v3-bad-video.png").convert("RGB")).astype(int)[8:40, -200:]
        assert (np.abs(err - (0xFF, 0xCC, 0x66)).sum(axis=2) < 90).sum() > 30, "the message is not in view"
        s = page.until(f"s.rendered > {s['rendered'] + 10} && !s.videoShown")
        assert s["videoBox"] is None and s["recordingFrames"] == FRAMES  # the model plays on
        errors = page.errors()
    finally:
        page.close()
    # The sign-in's 401; a video's range requests the player cut short as it seeks.
    assert only_reported(errors, "status of 401", "/api/recordings/") == []
