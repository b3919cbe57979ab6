"""The doctor's page on the clinic's server, in headless Chromium: sign in, find and make a
patient, a new visit's invitation, open the visit (the page connects to its room with a
token it never shows), and the session's end takes the page back to the sign-in."""

from __future__ import annotations

import asyncio
import io
import os
import threading
from pathlib import Path

import pytest

from test_hardening_page import Page, only_reported
from test_web_doctor import pytestmark  # noqa: F401 (skip mark)
from vrmi.clinic import accounts
from vrmi.clinic.server import ClinicConfig, ClinicServer
from vrmi.streaming.log import setup_logging

PASSWORD = "a long enough password"


@pytest.fixture
def clinic(tmp_path):
    """A ClinicServer (SQLite) on its own event loop thread, with one clinician."""
    setup_logging(io.StringIO())
    loop = asyncio.new_event_loop()
    threading.Thread(target=loop.run_forever, daemon=True).start()
    server = ClinicServer(ClinicConfig(data=tmp_path / "data", port=0, quic=False, idle_s=60))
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
