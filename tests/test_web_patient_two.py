"""Both hands live from the patient's page (#19 item 5), in headless Chromium against a real
clinic's server: the page's MediaPipe (room for two) finds both hands of its camera's frames, a
real photo beside its mirror image (as tests/test_pose_hands.py composes it), and sends both;
the doctor (a real socket) gets pose frames with both hands fitted, each of its side, each
where the camera saw it: mirrored about the camera's axis."""

from __future__ import annotations

import subprocess

import cv2
import numpy as np

from conftest import shared_testdata
from test_clinic_live_two import glb_side, two_hands
from test_web_patient import clinic, drive, pytestmark, shot, watch_live  # noqa: F401 (fixture, skip mark)


def two_hand_camera(tmp_path) -> str:
    """A fake camera (.y4m, looped by Chromium) of the composite, its height made even."""
    image = cv2.imread(str(shared_testdata("hands", "mmpose_onehand10k", "1402.jpg")))
    two = np.hstack([image, image[:, ::-1]])
    two = np.vstack([two, two[-(two.shape[0] % 2):]]) if two.shape[0] % 2 else two
    cv2.imwrite(str(tmp_path / "two.png"), two)
    out = tmp_path / "two.y4m"
    subprocess.run(["ffmpeg", "-loglevel", "error", "-y", "-loop", "1", "-i", str(tmp_path / "two.png"),
                    "-t", "2", "-vf", "fps=10", "-pix_fmt", "yuv420p", str(out)], check=True)
    return str(out)


def test_the_page_sends_both_hands_and_the_doctor_gets_both(clinic, tmp_path):  # noqa: F811
    _, _, photo, twin = two_hands()
    visit_id, secret = clinic.invite()
    seen, leave, watching = watch_live(clinic, visit_id, {
        "state": lambda k, m: k == "state" and m["stream"],
        "pose": lambda k, p: k == "pose" and p.second is not None and p.second.tracked,
    }, fetch=("second_model",), timeout_s=200)
    out = drive({"video": two_hand_camera(tmp_path), "phone": False, "allowCamera": True, "steps": [
        {"goto": f"{clinic.base}/join#invite={secret}"},
        {"until": "s.screen === 'consent'"},
        {"tap": "#consent-yes"},
        {"until": "s.liveSent >= 9", "timeout_ms": 200_000, "shot": shot(tmp_path, "both-hands-live")},
    ]}, timeout_s=300)
    clinic.loop.call_soon_threadsafe(leave.set)
    watching.result(200)
    state, pose = seen["state"], seen["pose"]
    assert out["stats"][-1]["liveSent"] >= 9
    # Two models, one of each side; each hand's rotations for the hello's joints.
    sides = (state["stream"]["side"], glb_side(seen["second_model"]))
    assert set(sides) == {"right", "left"}
    assert len(pose.quats) == len(pose.second.quats) == len(state["stream"]["moving"])
    # Mirrored about the camera's axis, at one height: the hand on the left is the photo's.
    (x1, y1, _), (x2, y2, _) = pose.translation, pose.second.translation
    assert x1 * x2 < 0 and abs(x1 + x2) < 0.2 * abs(x1 - x2) and abs(y1 - y2) < 0.03, (pose.translation,
                                                                                     pose.second.translation)
    assert sides[0 if x1 < x2 else 1] == photo.side and sides[1 if x1 < x2 else 0] == twin.side
