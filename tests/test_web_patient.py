"""The patient's page (src/vrmi/web/patient) in headless Chromium with a real hand video as its
camera, served over TLS with the clinic API's join routes by a small server of this test's
own (the clinic's server implements them for real): the invitation is redeemed, consent comes
before the camera, the detected hand is drawn over the preview, and the guidance follows the
picture (a dark video, a video without a hand). Also the pure modules' node tests."""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import subprocess
import threading
from pathlib import Path

import pytest
from aiohttp import web

from vrmi.streaming.tls import ensure_self_signed, server_context

REPO = Path(__file__).resolve().parent.parent
WEB = REPO / "src" / "vrmi" / "web"
MEDIAPIPE = REPO / "node_modules" / "@mediapipe" / "hands"
DRIVER = REPO / "tests" / "js" / "patient_page.mjs"
CHROMIUM = os.environ.get("VRMI_CHROMIUM", "/usr/bin/chromium")
VIDEO = REPO.parent / "shared" / "testdata" / "video" / "mediapipe_samples" / "hand_landmarker_test_video.mp4"
# The page's Content-Security-Policy as the clinic's server should send it: MediaPipe compiles
# WebAssembly, the photos are shown from blob: URLs.
CSP = ("default-src 'self'; script-src 'self' 'wasm-unsafe-eval'; img-src 'self' blob: data:; "
       "media-src 'self' blob:; connect-src 'self'; style-src 'self'; object-src 'none'; "
       "base-uri 'none'; frame-ancestors 'none'")
VISIT = {"id": "v-7", "clinic": "Riverside Hand Clinic", "clinician": "Dr Ada Moreau",
         "protocol": ["palm", "back", "fist", "spread", "thumb", "turn"]}
DEVICE = "device-credential-7"
# Invitations by secret: what /api/join answers.
REFUSED = {
    "used": (409, "this invitation was already used on another device; ask your clinic for a new link"),
    "old": (401, "this invitation has expired"),
    "gone": (403, "this invitation was revoked")}
JOINS = web.AppKey("joins", list)
TYPES = {".js": "text/javascript", ".css": "text/css", ".json": "application/json",
         ".wasm": "application/wasm"}

pytestmark = pytest.mark.skipif(shutil.which("node") is None or not Path(CHROMIUM).exists(),
                                reason="needs node and Chromium")


def static(root: Path):
    async def handler(request: web.Request) -> web.Response:
        target = (root / request.match_info["path"]).resolve()
        if root.resolve() not in target.parents or not target.is_file():
            raise web.HTTPNotFound()
        return web.Response(body=target.read_bytes(),
                            content_type=TYPES.get(target.suffix, "application/octet-stream"))
    return handler


async def page(request: web.Request) -> web.Response:
    return web.Response(body=(WEB / "patient" / "index.html").read_bytes(), content_type="text/html",
                        headers={"Content-Security-Policy": CSP})


async def join(request: web.Request) -> web.Response:
    body = await request.json()
    request.app[JOINS].append(body)
    secret = body.get("invite") or body.get("code")
    if secret in REFUSED:
        status, error = REFUSED[secret]
        return web.json_response({"error": error}, status=status)
    if secret not in ("good", "ABCD-EFGH"):
        return web.json_response({"error": "no such invitation"}, status=404)
    return web.json_response({"device": DEVICE, "visit": VISIT})


async def device_visit(request: web.Request) -> web.Response:
    if request.headers.get("Authorization") != f"Bearer {DEVICE}":
        return web.json_response({"error": "unknown device"}, status=401)
    return web.json_response(VISIT)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """The page and the join API over TLS, on their own event loop thread -> (base URL, app)."""
    if not (MEDIAPIPE / "hands.js").is_file():
        pytest.skip("@mediapipe/hands is not installed: run `npm ci`")
    cert, key = ensure_self_signed(tmp_path_factory.mktemp("tls"))
    app = web.Application()
    app[JOINS] = []
    app.add_routes([web.get("/join", page), web.get("/web/{path:.+}", static(WEB)),
                    web.get("/mediapipe/{path:[^/]+}", static(MEDIAPIPE)),
                    web.post("/api/join", join), web.get("/api/device/visit", device_visit)])
    loop = asyncio.new_event_loop()
    runner = web.AppRunner(app, access_log=None)
    threading.Thread(target=loop.run_forever, daemon=True).start()

    async def start() -> int:
        await runner.setup()
        site = web.TCPSite(runner, "127.0.0.1", 0, ssl_context=server_context(cert, key))
        await site.start()
        return site._server.sockets[0].getsockname()[1]  # type: ignore[union-attr]

    port = asyncio.run_coroutine_threadsafe(start(), loop).result(10)
    yield f"https://127.0.0.1:{port}", app
    asyncio.run_coroutine_threadsafe(runner.cleanup(), loop).result(10)
    loop.call_soon_threadsafe(loop.stop)


@pytest.fixture(scope="module")
def videos(tmp_path_factory) -> dict[str, Path]:
    """Fake cameras (.y4m, looped by Chromium) from the real hand video: the open hand
    (2.5 to 5.5 s), the same made dark, and a corner of it with no hand (the shirt)."""
    if not VIDEO.is_file():
        pytest.skip(f"{VIDEO} is missing")
    out = tmp_path_factory.mktemp("camera")
    filters = {"hand": "fps=10", "dark": "fps=10,lutyuv=y=val*0.12",
               "nohand": "fps=10,crop=280:158:360:0,scale=640:360"}
    paths = {}
    for name, vf in filters.items():
        paths[name] = out / f"{name}.y4m"
        subprocess.run(["ffmpeg", "-loglevel", "error", "-y", "-ss", "2.5", "-t", "3", "-i", str(VIDEO),
                        "-vf", vf, "-pix_fmt", "yuv420p", str(paths[name])], check=True)
    return paths


def drive(plan: dict) -> dict:
    r = subprocess.run(["node", str(DRIVER), json.dumps(plan)], capture_output=True, text=True, timeout=170)
    out = json.loads(r.stdout) if r.stdout.strip() else {}
    assert r.returncode == 0, f"{out.get('error')}\n{r.stderr}"
    assert out["pageErrors"] == [], out["pageErrors"]
    return out


def test_page_modules_in_node():
    r = subprocess.run(["node", "--test", str(REPO / "tests" / "js" / "patient_modules.test.mjs")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_phone_consent_then_the_camera_and_the_hand_drawn(server, videos, tmp_path):
    base, app = server
    shots = tmp_path
    out = drive({"video": str(videos["hand"]), "phone": True, "allowCamera": True, "steps": [
        {"goto": f"{base}/join#invite=good&fp=AB:CD"},
        {"until": "s.screen === 'consent'", "shot": str(shots / "consent.png")},
        {"tap": "#consent-yes"},
        {"until": "s.screen === 'capture' && s.detections >= 2 && s.hand", "timeout_ms": 90_000,
         "shot": str(shots / "capture.png")},
    ]})
    consent, capture = out["stats"][1], out["stats"][3]
    assert consent["visit"] == "v-7" and consent["detections"] == 0  # no camera before consent
    assert app[JOINS][-1] == {"invite": "good"}
    assert capture["hand"] and capture["advice"] != "guideNoHand"
    # The open palm, still and sharp, may already have given the palm's photo.
    assert (capture["step"], capture["photos"]) in (("palm", []), ("back", ["palm"]))
    print("detect ms", capture["detectMs"])


@pytest.mark.parametrize(("video", "advice"), [("dark", "guideDark"), ("nohand", "guideNoHand")])
def test_guidance_follows_the_picture(server, videos, tmp_path, video, advice):
    base, _ = server
    out = drive({"video": str(videos[video]), "phone": False, "allowCamera": True, "steps": [
        {"goto": f"{base}/join#invite=good"},
        {"until": "s.screen === 'consent'"},
        {"tap": "#consent-yes"},
        {"until": "s.screen === 'capture' && s.detections >= 2", "timeout_ms": 90_000,
         "shot": str(tmp_path / f"{video}.png")},
    ]})
    assert out["stats"][-1]["advice"] == advice


def test_refusals_a_reload_and_a_blocked_camera(server, videos, tmp_path):
    """A spent invitation: a clear page, nothing of the visit; a reload after joining uses the
    stored device credential (no second join); the camera refused: a page saying what to do."""
    base, app = server
    before = len(app[JOINS])
    out = drive({"video": str(videos["hand"]), "phone": True, "allowCamera": False, "steps": [
        {"goto": f"{base}/join#invite=used&fp=AB:CD"},
        {"until": "s.screen === 'error'", "shot": str(tmp_path / "used.png")},
        {"goto": f"{base}/join#invite=good"},
        {"until": "s.screen === 'consent'"},
        {"goto": f"{base}/join#invite=good"},  # the link again, after joining
        {"until": "s.screen === 'consent'"},
        {"reload": True},
        {"until": "s.screen === 'consent'"},
        {"tap": "#consent-yes"},
        {"until": "s.screen === 'camera'", "shot": str(tmp_path / "denied.png")},
    ]})
    used, denied = out["stats"][1], out["stats"][-1]
    assert used["errorKey"] == "errorUsed" and used["visit"] is None
    # The link again and the reload found the visit with the stored credential: no second join.
    assert app[JOINS][before:] == [{"invite": "used"}, {"invite": "good"}]
    assert out["stats"][6]["visit"] == "v-7"
    assert denied["cameraProblem"] == "Denied" and denied["detections"] == 0
