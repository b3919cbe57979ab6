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

from vrmi.streaming.log import setup_logging
from vrmi.streaming.server import RelayServer
from vrmi.streaming.tls import ensure_self_signed

REPO = Path(__file__).resolve().parent.parent
PAGE_JS = REPO / "tests" / "js" / "doctor_page.mjs"
CHROMIUM = os.environ.get("VRMI_CHROMIUM", "/usr/bin/chromium")
# The `vrmi` command of this checkout (not whatever vrmi is installed), through its own main: its
# errors end in one line and status 2 as a user sees them. CLI.format(command) is the same text.
CLI = "import sys; from vrmi.cli import main; sys.exit(main(sys.argv[1:]))"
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


def fetch_blob(srv, room: dict, name: str) -> bytes:
    req = urllib.request.Request(f"{srv.base_url}/api/room/blob/{name}",
                                 headers={"Authorization": f"Bearer {room['doctor_token']}"})
    with urllib.request.urlopen(req, context=srv.ca, timeout=10) as r:
        return r.read()


def blue_texture(path: Path) -> np.ndarray:
    """A texture no skin has: blue and cyan squares, so a screenshot shows it was applied.
    1024² with grain (a PNG of ~2.6 MB, like a real texture) and a confidence ramp in alpha."""
    yy, xx = np.mgrid[:1024, :1024]
    check = ((yy // 128 + xx // 128) % 2).astype(bool)
    img = np.where(check[..., None], [30, 60, 230], [20, 170, 220]).astype(float)
    img += np.random.default_rng(0).normal(0, 6, img.shape)
    rgba = np.dstack([np.clip(img, 0, 255), xx * 255 / 1023]).astype(np.uint8)
    Image.fromarray(rgba, "RGBA").save(path)
    return rgba


def watch_live(room: dict, tmp_path: Path, tmp_path_factory, url: str, *page_args: str) -> dict:
    """`vrmi patient` streams the sample (wearing the blue texture) while the page at url
    is shot twice; -> doctor_page.mjs's report, after checking the page had no errors."""
    patient = vrmi("patient", "--source", str(sample_video(tmp_path_factory)), "--join", room["invite"],
                   "--texture", str(tmp_path / "blue.png"), "--loop", "--duration", "60",
                   stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        r = subprocess.run(["node", str(PAGE_JS), url, str(tmp_path), "--texture",
                            "--wait-frames", "15", "--gap-ms", "700", *page_args],
                           capture_output=True, text=True, timeout=90)
    finally:
        patient.terminate()
        log = patient.communicate(timeout=20)[0]
    assert r.returncode == 0, r.stderr + log
    out = json.loads(r.stdout)
    assert out["pageErrors"] == []
    return out


def test_doctor_page_draws_the_live_textured_hand_moving(server, tmp_path, tmp_path_factory):
    room = create_room(server)
    rgba = blue_texture(tmp_path / "blue.png")
    out = watch_live(room, tmp_path, tmp_path_factory, room["doctor_link"])
    before, after = out["before"], out["after"]
    assert before["server"] == "connected" and before["patient"] == "live"
    # What travelled is the compact WebP the server holds, not the PNG.
    sent = fetch_blob(server, room, "texture")
    assert (tmp_path / "blue.png").stat().st_size > 2_000_000 and len(sent) <= 300_000
    assert before["textureSha"] == hashlib.sha256(sent).hexdigest()
    assert before["textureInfo"] == {"bytes": len(sent), "type": "image/webp", "width": 1024, "height": 1024}
    got = np.asarray(Image.open(io.BytesIO(sent)).convert("RGBA")).astype(int)
    assert np.abs(got - rgba).mean(axis=(0, 1)).max() < 8  # colour and confidence survive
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


def test_vr_session_under_the_iwer_emulator_renders_the_live_hand(server, tmp_path, tmp_path_factory):
    """Enter VR on the page with IWER's emulated Quest 3: XR frames are drawn with the hand
    placed in front of the headset, posed by the live stream."""
    room = create_room(server)
    blue_texture(tmp_path / "blue.png")
    out = watch_live(room, tmp_path, tmp_path_factory, room["doctor_link"] + "&xr=emulate", "--xr")
    before, after = out["before"], out["after"]
    assert before["xrPresenting"] and after["xrPresenting"]
    assert after["xrFrames"] > before["xrFrames"] >= 30
    assert after["lastDisplayed"] != before["lastDisplayed"], "no new pose shown in VR"
    assert not np.allclose(before["boneQuats"], after["boneQuats"], atol=1e-4), "the bones did not move"
    # Placed 0.4 m ahead of the head and 0.1 m below (placeInFront).
    offset = np.subtract(after["handRoot"]["position"], after["head"])
    assert np.hypot(offset[0], offset[2]) == pytest.approx(0.4, abs=0.01)
    assert offset[1] == pytest.approx(-0.1, abs=0.01)

    a, b = (np.asarray(Image.open(tmp_path / f).convert("RGB")).astype(int) for f in ("a.png", "b.png"))
    drawn = np.abs(a - BACKGROUND).sum(axis=2) > 40
    blue = (a[..., 2] > a[..., 0] + 40) & drawn
    assert drawn.sum() > 1000, "no hand drawn in the XR view"  # the headset's wide view: ~2000 px
    assert blue.sum() > 0.3 * drawn.sum(), "the hand in VR is not wearing the streamed texture"
    assert (np.abs(a - b).sum(axis=2) > 30).sum() > 200, "the hand did not move in VR"
    # Grabbed with the controller's grip and carried 0.2 m to the right.
    moved = np.subtract(out["grab"]["end"], out["grab"]["start"])
    assert moved == pytest.approx([0.2, 0, 0], abs=0.01)


def test_reconstruction_meshes_uploaded_play_on_the_page(server, tmp_path):
    """`vrmi upload` of a reconstruction session: its Draco meshes reach the page, which
    decodes them with three's DRACOLoader and plays them frame by frame."""
    import trimesh

    from vrmi.reconstruct.codec import encode_mesh
    from vrmi.reconstruct.geometry import Mesh
    from vrmi.reconstruct.pipeline import FrameResult
    from vrmi.reconstruct.storage import MeshSessionWriter
    from vrmi.records import Intrinsics

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.04)
    red = np.tile(np.array([[220, 30, 30]], np.uint8), (len(sphere.vertices), 1))
    path = tmp_path / "scan.mcap"
    writer = MeshSessionWriter(path, Intrinsics(500, 500, 320, 240, 640, 480), 10.0, method="realtime")
    for k in range(20):  # a red ball moving 10 cm right over 3 s
        mesh = Mesh((sphere.vertices + [0.005 * k, 0, 0.4]).astype(np.float32),
                    sphere.faces.astype(np.int32), red)
        writer.write(FrameResult(k, 0.15 * k, mesh, encode_mesh(mesh), 0.01, len(sphere.vertices)))
    writer.close()

    room = create_room(server)
    up = vrmi("upload", str(path), "--join", room["invite"], stdout=subprocess.PIPE,
              stderr=subprocess.STDOUT, text=True)
    log = up.communicate(timeout=60)[0]
    assert up.returncode == 0 and "20 meshes" in log, log
    r = subprocess.run(["node", str(PAGE_JS), room["doctor_link"], str(tmp_path), "--meshes",
                        "--gap-ms", "700"], capture_output=True, text=True, timeout=90)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    before, after = out["before"], out["after"]
    assert out["pageErrors"] == []
    assert before["scans"] == 20 and before["scanVertices"] == len(sphere.vertices)
    assert after["scanShownUs"] != before["scanShownUs"], "the meshes do not play"
    assert "reconstruction" in after["status"]

    a, b = (np.asarray(Image.open(tmp_path / f).convert("RGB")).astype(int) for f in ("a.png", "b.png"))
    view = slice(0, a.shape[0] - 70)
    red_px = (a[view, :, 0] > a[view, :, 2] + 60) & (a[view, :, 0] > 80)
    assert red_px.sum() > 2000, "the red mesh is not drawn"
    assert (np.abs(a[view] - b[view]).sum(axis=2) > 30).sum() > 200, "the mesh did not move"


def test_recording_shows_the_skin_as_each_key_frame_saw_it(server, tmp_path):
    """`vrmi upload` of a session with the texture's per-key-frame partials: on the page's
    "skin at this moment" surface the recording wears, over its fused texture, the partial of
    the last key frame at or before the playback time. Here the fused texture is blue, the key
    frame at 1 s red and the one at 2 s green, each seen everywhere (alpha 255); a photo's
    partial (yellow) is not one of the recording's moments."""
    import cv2

    from vrmi.hand import load_hand_model
    from vrmi.recording import SessionWriter
    from vrmi.records import Intrinsics, PoseFrame, SessionHeader
    from vrmi.texture import formats

    model = load_hand_model("right")
    quats = np.tile([0.0, 0.0, 0.0, 1.0], (model.num_joints, 1))
    quats[0] = [0.0, 0.0, 1.0, 0.0]  # the palm to the camera
    header = SessionHeader("anny", "right", np.zeros(model.num_betas), 1.0, "model-average",
                           model.joint_names, model.parents, Intrinsics(560, 560, 320, 240, 640, 480), 30.0)
    path = tmp_path / "session.mcap"

    def plain(bgr, alpha=None):
        img = np.zeros((1024, 1024, 3 if alpha is None else 4), np.uint8)
        img[...] = bgr if alpha is None else (*bgr, alpha)
        return img

    with SessionWriter(path, header) as w:
        for i in range(90):  # 3 s, still: only the skin changes
            w.write_pose(PoseFrame(i, i / 30, True, 1.0, quats, np.array([0.0, 0.05, 0.45])))
        w.write_blob(formats.TEXTURE, 3.0, formats.encode(plain((200, 60, 20)), "png"),
                     {"format": "png", "size": 1024})
        for t, bgr, source in ((1.0, (30, 30, 220), "video"), (2.0, (40, 200, 40), "video"),
                               (2.9, (20, 220, 220), "palm.jpg")):  # a photo's: no moment of the video
            w.write_blob(formats.KEYFRAME, t, formats.encode(plain(bgr, 255), "webp"),
                         {"format": "webp", "size": 1024, "source": source})

    room = create_room(server)
    up = vrmi("upload", str(path), "--join", room["invite"], stdout=subprocess.PIPE,
              stderr=subprocess.STDOUT, text=True)
    log = up.communicate(timeout=60)[0]
    assert up.returncode == 0 and "2 texture key frames" in log, log
    times = [[0.5, None], [1.5, 1_000_000], [2.5, 2_000_000]]
    r = subprocess.run(["node", str(PAGE_JS), room["doctor_link"], str(tmp_path),
                        "--moment", json.dumps(times)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["pageErrors"] == []
    assert [m["momentShownUs"] for m in out["moments"]] == [None, 1_000_000, 2_000_000]
    # The uploader has gone: the recording plays on, nothing is "frozen".
    status = out["moments"][-1]["status"]
    assert "patient offline" in status and "recording" in status and "frozen" not in status, status
    colours = []
    for k in range(3):
        shot = cv2.cvtColor(cv2.imread(str(tmp_path / f"moment-{k}.png")), cv2.COLOR_BGR2RGB).astype(int)
        view = shot[: shot.shape[0] - 70]
        drawn = np.abs(view - BACKGROUND).sum(axis=2) > 40
        assert drawn.sum() > 2000, f"no hand drawn at {times[k][0]} s"
        colours.append(view[drawn].mean(axis=0))  # R, G, B
    (r0, g0, b0), (r1, g1, b1), (r2, g2, b2) = colours
    assert b0 > r0 + 40 and b0 > g0, f"before the first key frame: not the fused (blue) texture: {colours[0]}"
    assert r1 > b1 + 40 and r1 > g1 + 40, f"at 1.5 s: not the red key frame: {colours[1]}"
    assert g2 > r2 + 40 and g2 > b2 + 40, f"at 2.5 s: not the green key frame: {colours[2]}"
    assert all(m["keyframesOfRecording"] for m in out["moments"])

    # An upload stopped halfway: a newer recording, but not its key frames. The room's key
    # frames are of the other recording, so this one wears its fused texture throughout.
    from vrmi.hand.articulation import build_articulation
    from vrmi.pipeline.upload import recording_blob
    from vrmi.streaming.invitation import parse_invitation, tls_for
    from vrmi.streaming.publisher import Publisher

    frames = [PoseFrame(i, i / 30, True, 1.0, quats, np.array([0.0, 0.05, 0.45])) for i in range(60)]
    newer = recording_blob(frames, build_articulation(model).moving_joints)

    async def send_recording():
        inv = parse_invitation(room["invite"])
        pub = Publisher(inv, tls_for(inv))
        task = asyncio.create_task(pub.run())
        await asyncio.wait_for(pub.publish_blob("recording", newer), 20)
        pub.stop()
        await task

    asyncio.run(send_recording())
    r = subprocess.run(["node", str(PAGE_JS), room["doctor_link"], str(tmp_path),
                        "--moment", "[[1.5, null]]"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    shown = got["moments"][0]
    assert got["pageErrors"] == [] and shown["recordingFrames"] == 60 and shown["keyframes"] == 2
    assert not shown["keyframesOfRecording"] and shown["momentShownUs"] is None
    shot = cv2.cvtColor(cv2.imread(str(tmp_path / "moment-0.png")), cv2.COLOR_BGR2RGB).astype(int)
    view = shot[: shot.shape[0] - 70]
    r3, g3, b3 = view[np.abs(view - BACKGROUND).sum(axis=2) > 40].mean(axis=0)
    assert b3 > r3 + 40 and b3 > g3, f"another recording's key frame on this one: {(r3, g3, b3)}"
