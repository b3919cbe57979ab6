"""Both hands live on the doctor's page (#19 item 5), in headless Chromium on the clinic's
server: the patient's device sends both hands' landmarks (MediaPipe's, of a real photo beside
its mirror image: test_clinic_live_two), the server fits each, and the page draws the second
hand live (the second_model of the other side) where the camera saw it beside the first: the
photo's hand on the left, its twin on the right, at one height; a screenshot of it."""

from __future__ import annotations

import asyncio
import dataclasses
import os
import threading
import time
from pathlib import Path

import aiohttp
import sqlalchemy as sa

from test_clinic_live_two import frames, two_hands
from test_hardening_page import only_reported
from test_web_clinic import clinic  # noqa: F401 (fixture)
from test_web_compare import signed_in
from test_web_doctor import pytestmark  # noqa: F401 (skip mark)
from test_web_workspace import VIEW
from vrmi.clinic import invitations, schema, visits
from vrmi.streaming.invitation import parse_invitation, redeem, tls_for
from vrmi.streaming.landmarks import encode_landmarks


def _visit(server) -> tuple[str, str]:
    """A patient's visit and its invitation's secret."""
    with server.clinic.db.session() as s:
        moreau = s.scalar(sa.select(schema.Clinician).where(schema.Clinician.username == "moreau"))
        pid = visits.create_patient(s, server.clinic.sealer, moreau, reference="MRN-3", name="Ada L").id
        v = visits.create_visit(s, moreau, pid, protocol="both hands live")
        secret, _ = invitations.issue_invitation(s, v, 3600, actor="system")
        return v.id, secret


def _patient(server, secret: str, devices: Path, stop: threading.Event) -> threading.Thread:
    """The patient's device on a thread: redeems the invitation, then sends the frames at 30
    a second over and over (the photo's hand alone at first, then both) until stop."""
    async def send() -> None:
        inv = parse_invitation(server.invite_link(secret))
        tls = tls_for(inv)
        joined = await redeem(inv, tls, devices=devices)
        url = f"wss://127.0.0.1:{server.relay.port}/ws/patient"
        async with aiohttp.ClientSession() as http:
            ws = await http.ws_connect(url, ssl=tls, protocols=("vrmi.1",),
                                       headers={"Authorization": f"Bearer {joined.token}"})
            sent, i, seq = frames(), 0, 0
            while not stop.is_set():  # each frame stamped as it goes (the clocks are one here)
                m = dataclasses.replace(sent[i], seq=seq, capture_us=time.time_ns() // 1000)
                await ws.send_bytes(encode_landmarks(m))
                seq += 1
                await asyncio.sleep(1 / 30)
                i = i + 1 if i + 1 < len(sent) else len(sent) - 20  # both hands from there on
            await ws.close()

    t = threading.Thread(target=lambda: asyncio.run(send()), daemon=True)
    t.start()
    return t


def test_the_doctor_sees_both_hands_live_where_they_are(clinic, tmp_path):  # noqa: F811
    shots = Path(os.environ.get("VRMI_SHOTS", tmp_path))
    shots.mkdir(parents=True, exist_ok=True)
    vid, secret = _visit(clinic)
    _, _, photo, twin = two_hands()
    stop = threading.Event()
    page = signed_in(clinic, vid, "MRN-3")
    sender = _patient(clinic, secret, tmp_path / "phone", stop)
    try:
        s = page.until("s.compare !== null && s.compare.secondHand && s.compare.visible"
                       " && s.secondHandLoaded.live > 10 && s.rendered > 30", 90)
        s = page.until(f"s.rendered > {s['rendered'] + 60}")  # framed: the pair eased to the middle
        s = page.ask(shot=str(shots / "h2-both-hands-live.png"))["stats"]
        assert s["source"] == "live" and not s["mirrored"]
        assert s["compare"]["side"] == twin.side and s["compare"]["sync"] == "same"
        (xa, ya, _), (xb, yb, _) = s["handScreen"], s["compare"]["handScreen"]
        # The photo's hand on the left, its twin mirrored to the right, at one height: where
        # the camera saw them; the pair framed together, beside the open panel.
        assert xa < xb and abs(ya - yb) < 0.1 * VIEW[1], s
        assert VIEW[0] / 2 <= (xa + xb) / 2 < 0.8 * VIEW[0], (xa, xb)
        errors = page.errors()
    finally:
        stop.set()
        sender.join(10)
        page.close()
    assert only_reported(errors, "status of 401") == []
