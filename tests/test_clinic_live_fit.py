"""A browser's live capture: the page sends its hand landmarks (not video), the clinic's
server fits the hand model to them and the doctor gets the stream's hello, the fitted hand's
model and a pose frame per frame, as from `vrmi patient`. Landmarks: MediaPipe's, of frames
of a real hand video (tests/js/fixtures/hand_landmarks.json)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import statistics
import time
from pathlib import Path

import aiohttp
import numpy as np

from test_clinic_server import Browser, add_clinician, new_visit, run
from test_streaming_server import until
from vrmi.streaming import wire
from vrmi.streaming.invitation import parse_invitation, redeem, tls_for
from vrmi.streaming.landmarks import WireLandmarks, decode_landmarks, encode_landmarks

FIXTURE = Path(__file__).parent / "js" / "fixtures" / "hand_landmarks.json"


def landmark_frames(n: int) -> list[WireLandmarks]:
    """n frames moving from the open hand to the fist and back, as the page would send them."""
    shots = json.loads(FIXTURE.read_text())
    a, b = (shots[k]["hands"][0] for k in ("open_palm", "fist"))
    w, h = shots["open_palm"]["width"], shots["open_palm"]["height"]
    out = []
    for i in range(n):
        f = 0.5 - 0.5 * np.cos(2 * np.pi * i / n)
        image = (1 - f) * np.array(a["landmarks"])[:, :2] + f * np.array(b["landmarks"])[:, :2]
        world = (1 - f) * np.array(a["world"]) + f * np.array(b["world"])
        # MediaPipe labels a raw camera frame as if mirrored: its "Left" is a right hand.
        out.append(WireLandmarks(i, time.time_ns() // 1000, True, a["score"], w, h, "right",
                                 image, world))
    return out


def test_landmarks_round_trip_and_bad_ones_are_refused():
    m = landmark_frames(3)[1]
    back = decode_landmarks(encode_landmarks(m))
    assert len(encode_landmarks(m)) == 444 and back.side == "right" and back.seq == 1
    assert np.allclose(back.image, m.image, atol=1e-6) and np.allclose(back.world, m.world, atol=1e-6)
    import pytest

    from vrmi.streaming.errors import WireError

    bad = bytearray(encode_landmarks(m))
    bad[24:28] = np.float32(np.nan).tobytes()
    for data in (bytes(bad), encode_landmarks(m)[:100]):
        with pytest.raises(WireError):
            decode_landmarks(data)


@contextlib.asynccontextmanager
async def live_room(server, b: Browser, tmp_path: Path):
    """A visit with a clinician watching and the patient's device connected: (the visit, the
    doctor's token, the doctor's socket, the patient's socket)."""
    add_clinician(server, "ada")
    assert await b.sign_in("ada") == 200
    v = await new_visit(b)
    inv = parse_invitation(v["invite"])
    joined = await redeem(inv, tls_for(inv), devices=tmp_path / "phone")
    _, watch = await b.call("POST", f"/api/visits/{v['visit']['id']}/watch")
    ws_url = f"wss://127.0.0.1:{server.relay.port}/ws"
    doctor = await b.http.ws_connect(f"{ws_url}/doctor", ssl=b.pin,
                                     protocols=("vrmi.1", f"bearer.{watch['token']}"))
    async with aiohttp.ClientSession() as phone:
        patient = await phone.ws_connect(f"{ws_url}/patient", ssl=b.pin, protocols=("vrmi.1",),
                                         headers={"Authorization": f"Bearer {joined.token}"})
        yield v, watch["token"], doctor, patient


async def send_frames(patient, frames: list[WireLandmarks]) -> None:
    """The frames over the patient's socket at 30 a second, as the page sends them."""
    for m in frames:
        await patient.send_bytes(encode_landmarks(m))
        await asyncio.sleep(1 / 30)


def test_the_server_fits_a_browsers_landmarks_for_the_doctor(tmp_path, database_url):
    frames = landmark_frames(60)

    async def body(server, b: Browser):
        async with live_room(server, b, tmp_path) as (_, _, doctor, patient):
            await send_frames(patient, frames)
            state = await until(doctor, lambda k, msg: k == "state" and msg["stream"], 20)
            assert state["stream"]["side"] == "right" and state["stream"]["moving"]
            await until(doctor, lambda k, msg: k == "blob" and msg["blob"] == "model", 20)
            tracked = await until(doctor, lambda k, p: k == "pose" and p.tracked, 20)
            assert len(tracked.quats) == len(state["stream"]["moving"])
            # One hand in view: a one-hand frame, as before both hands were fitted.
            assert tracked.second is None and len(wire.encode_pose(tracked)) == 87
            await patient.close()
        fits = server.fits
        assert len(fits.step_ms) >= 10
        return {"server_ms_per_live_frame": statistics.median(fits.step_ms),
                "uplink_bytes_per_frame": len(encode_landmarks(frames[0]))}

    run(tmp_path, database_url, body)
