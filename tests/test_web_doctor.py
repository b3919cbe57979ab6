"""The doctor's page in headless Chromium, fed live by a `vrmi patient` process
that tracks the synthetic sample video: the hand is drawn, textured and moving."""

from __future__ import annotations

import asyncio
import hashlib
import io
import json
import os
import shutil
import ssl
import subprocess
import sys
import threading
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from vrmi.streaming.server import RelayServer, setup_logging
from vrmi.streaming.tls import ensure_self_signed

REPO = Path(__file__).resolve().parent.parent
PAGE_JS = REPO / "tests" / "js" / "doctor_page.mjs"
CHROMIUM = os.environ.get("VRMI_CHROMIUM", "/usr/bin/chromium")
# A `vrmi <command>` that works whether or not the command list names it yet.
CLI = ("import argparse, sys; from vrmi.cli import {0} as c; p = argparse.ArgumentParser(prog='vrmi'); "
       "s = p.add_subparsers(dest='command'); c.add_parser(s); sys.exit(c.run(p.parse_args(sys.argv[1:])))")
BACKGROUND = np.array([0x20, 0x24, 0x2A])

pytestmark = pytest.mark.skipif(shutil.which("node") is None or not Path(CHROMIUM).exists(),
                                reason="needs node and Chromium")


def sample_video(tmp_path_factory) -> Path:
    demo = REPO / "out" / "demo" / "sample" / "video.mp4"
    if demo.exists():
        return demo
    out = tmp_path_factory.mktemp("sample")
    subprocess.run([sys.executable, "-m", "vrmi.cli", "synth", "-o", str(out)], check=True)
    return out / "video.mp4"


def vrmi(command: str, *args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", CLI.format(command), command, *args], **kw)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """An in-process server on its own event loop thread."""
    cert, key = ensure_self_signed(tmp_path_factory.mktemp("tls"))
    loop = asyncio.new_event_loop()
    setup_logging(io.StringIO())
    srv = RelayServer(cert, key, port=0)
    threading.Thread(target=loop.run_forever, daemon=True).start()
    asyncio.run_coroutine_threadsafe(srv.start(), loop).result(10)
    srv.ca = ssl.create_default_context(cafile=str(cert))
    yield srv
    asyncio.run_coroutine_threadsafe(srv.stop(), loop).result(10)
    loop.call_soon_threadsafe(loop.stop)


def create_room(srv) -> dict:
    req = urllib.request.Request(f"{srv.base_url}/api/rooms", method="POST",
                                 headers={"Authorization": f"Bearer {srv.doctor_key}"})
    with urllib.request.urlopen(req, context=srv.ca, timeout=10) as r:
        return json.load(r)


def blue_texture(path: Path) -> bytes:
    """A texture no skin has: blue and cyan squares, so a screenshot shows it was applied."""
    yy, xx = np.mgrid[:256, :256]
    check = ((yy // 32 + xx // 32) % 2).astype(bool)
    img = np.where(check[..., None], [30, 60, 230], [20, 170, 220]).astype(np.uint8)
    Image.fromarray(img).save(path)
    return path.read_bytes()


def test_doctor_page_draws_the_live_textured_hand_moving(server, tmp_path, tmp_path_factory):
    room = create_room(server)
    png = blue_texture(tmp_path / "blue.png")
    patient = vrmi("patient", "--source", str(sample_video(tmp_path_factory)), "--join", room["invite"],
                   "--texture", str(tmp_path / "blue.png"), "--loop", "--duration", "60",
                   stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        r = subprocess.run(["node", str(PAGE_JS), room["doctor_link"], str(tmp_path), "--texture",
                            "--wait-frames", "15", "--gap-ms", "700"],
                           capture_output=True, text=True, timeout=90)
    finally:
        patient.terminate()
        log = patient.communicate(timeout=20)[0]
    assert r.returncode == 0, r.stderr + log
    out = json.loads(r.stdout)
    before, after = out["before"], out["after"]
    assert out["pageErrors"] == []
    assert before["server"] == "connected" and before["patient"] == "live"
    assert before["textureSha"] == hashlib.sha256(png).hexdigest()
    assert before["bones"] == 16 and after["received"] > before["received"]
    assert after["lastDisplayed"] != before["lastDisplayed"]
    assert "patient live" in after["status"] and "latency" in after["status"]
    assert after["latencyMedianMs"] is not None and 0 < after["latencyMedianMs"] < 1000

    a, b = (np.asarray(Image.open(tmp_path / f).convert("RGB")).astype(int) for f in ("a.png", "b.png"))
    view = slice(0, a.shape[0] - 70)  # above the status line and the VR button
    drawn = np.abs(a[view] - BACKGROUND).sum(axis=2) > 40
    blue = (a[view, :, 2] > a[view, :, 0] + 40) & drawn
    moved = np.abs(a[view] - b[view]).sum(axis=2) > 30
    assert drawn.sum() > 2000, "no hand drawn"
    assert blue.sum() > 0.3 * drawn.sum(), "the hand is not wearing the streamed texture"
    assert moved.sum() > 200, "the hand did not move between the two screenshots"
