"""The doctor's page on the clinic's server, in headless Chromium: sign in, find and make a
patient, a new visit's invitation, open the visit (the page connects to its room with a
token it never shows), and the session's end takes the page back to the sign-in."""

from __future__ import annotations

import asyncio
import io
import os
import threading
import time
from pathlib import Path

import pytest
import sqlalchemy as sa

from test_hardening_page import Page, only_reported
from test_streaming_server import STREAM, pose
from test_web_doctor import pytestmark  # noqa: F401 (skip mark)
from vrmi.clinic import accounts, invitations, jobs, schema, visits
from vrmi.clinic.server import ClinicConfig, ClinicServer
from vrmi.streaming.invitation import parse_invitation, redeem, tls_for
from vrmi.streaming.log import setup_logging
from vrmi.streaming.publisher import Publisher

PASSWORD = "a long enough password"


@pytest.fixture
def clinic(tmp_path):
    """A ClinicServer (SQLite) on its own event loop thread, with one clinician."""
    log = io.StringIO()
    setup_logging(log)
    loop = asyncio.new_event_loop()
    threading.Thread(target=loop.run_forever, daemon=True).start()
    server = ClinicServer(ClinicConfig(data=tmp_path / "data", port=0, quic=False, idle_s=60))
    server.log = log  # the server's events, for a test to count
    asyncio.run_coroutine_threadsafe(server.start(), loop).result(20)
    with server.clinic.db.session() as s:
        accounts.add_clinician(s, "moreau", "Dr Ada Moreau", PASSWORD)
    yield server
    asyncio.run_coroutine_threadsafe(server.stop(), loop).result(20)
    loop.call_soon_threadsafe(loop.stop)


def test_sign_in_patients_visit_and_watch(clinic, tmp_path):
    shots = Path(os.environ.get("VRMI_SHOTS", tmp_path))
    page = Page(clinic.base_url + "/")
    try:
        page.until("s.server === 'sign in, then open a visit'")
        page.ask(shot=str(shots / "1-signin.png"))
        page.ask(fill={"#signin-user": "moreau", "#signin-password": "wrong password here"},
                 click="#signin button[type=submit]")
        page.ask(text="#signin-error", expect="wrong username or password")
        page.ask(fill={"#signin-user": "moreau", "#signin-password": PASSWORD},
                 click="#signin button[type=submit]")
        page.ask(text="#whoami", expect="Dr Ada Moreau (clinician)")
        page.ask(fill={"#new-patient-ref": "MRN-0042", "#new-patient-name": "Grace Hopper"},
                 click="#new-patient button[type=submit]")
        page.ask(text="#patients", expect="MRN-0042")
        page.ask(text="#visits-of", expect="P-")
        page.ask(click="#new-visit")
        code = page.ask(text="#invitation-code", expect="-")["text"]
        assert len(code) == 9 and code[4] == "-"
        page.ask(shot=str(shots / "2-visit.png"))
        page.ask(click="#visits .row")  # opens the visit: the page starts afresh on it
        stats = page.until("s.server === 'connected'", 30)
        assert stats["patient"] == "waiting"
        page.ask(text="#watching", expect="watching visit")
        page.ask(shot=str(shots / "3-watching.png"))
        page.ask(click="#signout")
        page.until("s.server === 'sign in, then open a visit'")
        # Chromium logs each 401 it was answered: before the sign-in, and the wrong password.
        assert only_reported(page.errors(), "status of 401") == []
    finally:
        page.close()


class Device:
    """A patient's device on its own loop thread: redeems the invitation, connects, and
    streams pose frames when told (the real Publisher)."""

    def __init__(self, invite: str, home: Path) -> None:
        self.loop = asyncio.new_event_loop()
        threading.Thread(target=self.loop.run_forever, daemon=True).start()
        inv = parse_invitation(invite)
        joined = self.call(redeem(inv, tls_for(inv), devices=home))
        self.pub = self.call(self._publisher(joined, tls_for(inv)))
        self.run = asyncio.run_coroutine_threadsafe(self.pub.run(), self.loop)

    @staticmethod
    async def _publisher(joined, tls) -> Publisher:
        pub = Publisher(joined, tls)
        pub.set_stream(STREAM)
        return pub

    def call(self, coro):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(30)

    def poses(self, n: int) -> None:
        async def send():
            for seq in range(n):
                self.pub.publish_pose(pose(seq, self.pub))
                await asyncio.sleep(0.05)
        self.call(send())

    def leave(self) -> None:
        self.loop.call_soon_threadsafe(self.pub.stop)
        self.run.result(10)
        self.loop.call_soon_threadsafe(self.loop.stop)


def visit_of(server, username: str) -> tuple[str, str, str]:
    """A patient of the clinician with one visit -> (patient id, visit id, invitation link)."""
    with server.clinic.db.session() as s:
        who = s.scalar(sa.select(schema.Clinician).where(schema.Clinician.username == username))
        p = visits.create_patient(s, server.clinic.sealer, who, reference="MRN-7")
        v = visits.create_visit(s, who, p.id)
        secret, _ = invitations.issue_invitation(s, v, 3600, actor="system")
        return p.id, v.id, server.invite_link(secret)


def test_the_panel_follows_the_visit_and_its_job_and_a_closed_visit_stops(clinic, tmp_path):
    shots = Path(os.environ.get("VRMI_SHOTS", tmp_path))
    pid, vid, invite = visit_of(clinic, "moreau")
    page = Page(clinic.base_url + "/")
    try:
        page.ask(viewport=[900, 1000])  # the whole panel in the screenshots
        page.until("s.server === 'sign in, then open a visit'")
        page.ask(fill={"#signin-user": "moreau", "#signin-password": PASSWORD},
                 click="#signin button[type=submit]")
        page.ask(click="#patients .row")
        page.ask(text="#visits .state", expect="waiting for the patient")
        device = Device(invite, tmp_path / "phone")
        page.ask(text="#visits .state", expect="patient connected")
        device.poses(40)
        page.ask(text="#visits .state", expect="recording", shot=str(shots / "p1-recording.png"))
        device.leave()
        page.ask(text="#visits .state", expect="waiting for the patient")
        # A job on an upload: its progress, then its failure and the reason, as they happen.
        with clinic.clinic.db.session() as s:
            v = s.get_one(schema.Visit, vid)
            video = visits.add_recording(s, v, "video", "upload", "obj/video", "0" * 64, 1, actor="device:1")
            visits.set_state(s, v, "processing", actor="system")
            job = schema.Job(recording_id=video.id, state="processing", progress=0.42)
            s.add(job)
            s.flush()
            job_id = job.id
        page.ask(text="#visits .jobs", expect="processing 42 %")
        page.ask(text="#visits .state", expect="processing", shot=str(shots / "p2-processing.png"))
        with clinic.clinic.db.session() as s:
            jobs.fail(s, s.get_one(schema.Job, job_id), "no_hand")
        page.ask(text="#visits .jobs", expect="failed: No hand could be seen")
        page.ask(text="#visits .state", expect="waiting for the patient", shot=str(shots / "p3-failed.png"))
        # Closed while watched: the page says so in plain words and tries no more.
        page.ask(click="#visits .row")
        page.until("s.server === 'connected'", 30)
        page.ask(click="#visits .close")
        page.ask(click="#visits .close")
        page.until("s.server === 'closed'", 20)
        page.ask(text="#status", expect="This visit is closed")
        # Opened again: the same, at once, and no reconnection after it.
        page.ask(reload=True)
        page.until("s.server === 'closed'", 30)
        refused = clinic.log.getvalue().count('"route":"/ws/doctor"')
        assert refused >= 1  # its connection was refused: the room is closed
        time.sleep(3)  # a page still retrying would have tried again by now (250 ms, 500 ms, ...)
        assert clinic.log.getvalue().count('"route":"/ws/doctor"') == refused
        page.ask(text="#status", expect="This visit is closed", shot=str(shots / "p4-closed.png"))
        errors = page.errors()
    finally:
        page.close()
    assert only_reported(errors, "status of 401", "status of 403") == []
