"""Both hands live (#19 item 5): the patient's page sends both hands' landmarks of a frame, the
clinic's server fits each (its own tracker, the hands told apart by continuity and side as
offline), and the doctor gets the second hand's model (second_model, the other side) and
each pose frame with both hands, each where the camera saw it; the live take holds both.

The landmarks are MediaPipe's (the Python one; the page runs the same model) of a real photo
beside its mirror image (as tests/test_pose_hands.py composes it): a hand and its other-side
twin, whose fitted wrists must lie mirrored about the camera's axis."""

from __future__ import annotations

import functools
import json
import statistics
import struct
import time

import cv2
import numpy as np

from conftest import shared_testdata
from test_clinic_live import live_recordings
from test_clinic_live_fit import live_room, send_frames
from test_clinic_server import Browser, run
from test_streaming_server import until
from vrmi.clinic import live
from vrmi.pose.detector import Detection, HandDetector
from vrmi.pose.hands import distinct
from vrmi.streaming import wire
from vrmi.streaming.landmarks import HandLandmarks, WireLandmarks, encode_landmarks

ALONE, BOTH = 10, 40  # frames with the photo's hand alone, then with its twin beside it


@functools.cache
def two_hands() -> tuple[int, int, Detection, Detection]:
    """The composite's size and MediaPipe's two hands in it: the photo's (left half), its twin's."""
    image = cv2.imread(str(shared_testdata("hands", "mmpose_onehand10k", "1402.jpg")))
    two = np.hstack([image, image[:, ::-1]])
    with HandDetector(video=False, max_hands=2) as d:
        found = distinct(d.detect_hands(two))
    assert len(found) == 2, "MediaPipe finds both hands of the composite"
    photo, twin = sorted(found, key=lambda h: h.keypoints2d[:, 0].mean())
    assert photo.side != twin.side
    return two.shape[1], two.shape[0], photo, twin


def _hand(d: Detection, w: int, h: int) -> HandLandmarks:
    return HandLandmarks(d.score, d.side, d.keypoints2d / [w, h], d.world)


def frames() -> list[WireLandmarks]:
    """The photo's hand alone, then both, the detector's order changing every frame (which is
    first on the wire says nothing of which hand it is)."""
    w, h, photo, twin = two_hands()
    out = []
    for i in range(ALONE + BOTH):
        hands = [_hand(photo, w, h)] + ([_hand(twin, w, h)] if i >= ALONE else [])
        if i % 2:
            hands.reverse()
        a = hands[0]
        out.append(WireLandmarks(i, time.time_ns() // 1000, True, a.score, w, h, a.side, a.image, a.world,
                                 hands[1] if len(hands) > 1 else None))
    return out


def glb_side(data: bytes) -> str:
    """The side a hand model's GLB names (asset.extras.vrmi.side, as the page reads it)."""
    (size,) = struct.unpack_from("<I", data, 12)
    return json.loads(data[20:20 + size])["asset"]["extras"]["vrmi"]["side"]


def test_the_doctor_gets_both_hands_each_where_the_camera_saw_it(tmp_path, database_url, monkeypatch):
    monkeypatch.setattr(live, "FLUSH_S", 0.2)
    sent = frames()
    _, _, photo, twin = two_hands()

    async def body(server, b: Browser):
        async with live_room(server, b, tmp_path) as (v, token, doctor, patient):
            await send_frames(patient, sent)
            state = await until(doctor, lambda k, msg: k == "state" and msg["stream"], 20)
            # Told by a blob notice, or by a state (the relay sends a slow doctor the newest state
            # in place of the notices it has not sent yet).
            told = await until(doctor, lambda k, msg: (k == "blob" and msg["blob"] == "second_model")
                               or (k == "state" and "second_model" in msg["blobs"]), 20)
            notice = told if told["kind"] == "blob" else told["blobs"]["second_model"]
            last = sent[-1].capture_us  # the newest frame is always fitted (a slow fit drops older ones)
            pose = await until(doctor, lambda k, p: k == "pose" and p.capture_us == last, 20)
            await patient.close()
        r = await b.http.get(f"https://127.0.0.1:{server.relay.port}/api/room/blob/second_model",
                             ssl=b.pin, headers={"Authorization": f"Bearer {token}"})
        model = await r.read()
        (rec,) = await live_recordings(b, v["visit"]["id"])
        _, take = await b.call("GET", f"/api/recordings/{rec['id']}")
        return state, notice, model, pose, take, list(server.fits.step_ms)

    out: dict = {}

    async def keep(server, b):
        out["got"] = await body(server, b)

    run(tmp_path, database_url, keep)
    state, notice, model, pose, take, step_ms = out["got"]
    # The first hand is the one seen first; the second is the other side, its own model.
    assert state["stream"]["side"] == photo.side and glb_side(model) == twin.side
    assert notice["size"] == len(model)
    n = len(state["stream"]["moving"])
    assert pose.tracked and pose.second is not None and pose.second.tracked
    assert len(pose.quats) == n == len(pose.second.quats)
    # Where the camera saw them: the photo's hand left of the camera's axis, its twin mirrored
    # to the right, at the same height and depth (both hands of one frame, one camera).
    (x1, y1, z1), (x2, y2, z2) = pose.translation, pose.second.translation
    assert x1 < 0 < x2 and abs(x1 + x2) < 0.15 * (x2 - x1), (pose.translation, pose.second.translation)
    assert abs(y1 - y2) < 0.02 and abs(z1 - z2) < 0.05 * z1, (pose.translation, pose.second.translation)
    # The live take holds both hands: the pose frames as sent, each hand's angles.
    _, records = live.read_live(take)
    poses = [wire.decode_pose(f) for _, f in records]
    assert sum(p.second is not None and p.second.tracked for p in poses) >= BOTH // 2
    assert all(p.second is None for p in poses if p.capture_us < sent[ALONE].capture_us)
    first, second = live.read_live_angles(take), live.read_live_angles(take, hand=1)
    assert len(first) >= len(poses) - 1 and len(second) >= BOTH // 2
    assert {a.index for _, a in second} <= {a.index for _, a in first}
    print(json.dumps({"server_ms_per_two_hand_frame": statistics.median(step_ms[-BOTH // 2:]),
                      "uplink_bytes_per_two_hand_frame": len(encode_landmarks(sent[-1])),
                      "pose_bytes_two_hands": len(wire.encode_pose(pose))}))

