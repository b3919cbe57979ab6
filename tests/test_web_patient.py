"""The patient's page (src/vrmi/web/patient) in headless Chromium with a real hand video as its
camera, against a real clinic's server (ClinicServer on SQLite, its own TLS): the invitation is
redeemed at /api/join (a second device is refused), consent comes before the camera, the
detected hand is drawn over the preview, the guidance follows the picture (a dark video, a
video without a hand), and the guided capture's video and photo are sent with tus through a
connection the test cuts halfway, then resumed after a reload; stopped and deleted while sending,
the server forgets the upload under way. Also the pure modules' node tests."""

from __future__ import annotations

import asyncio
import hashlib
import json
import os
import shutil
import subprocess
import threading
import time
from pathlib import Path

import aiohttp
import pytest
import sqlalchemy as sa

from test_clinic_server import PASSWORD
from test_hardening_page import Outage
from vrmi.clinic import accounts, invitations, schema, visits
from vrmi.clinic.server import ClinicConfig, ClinicServer

REPO = Path(__file__).resolve().parent.parent
MEDIAPIPE = REPO / "node_modules" / "@mediapipe" / "hands"
TUS_JS = REPO / "node_modules" / "tus-js-client" / "dist" / "tus.min.js"
DRIVER = REPO / "tests" / "js" / "patient_page.mjs"
CHROMIUM = os.environ.get("VRMI_CHROMIUM", "/usr/bin/chromium")
VIDEO = REPO.parent / "shared" / "testdata" / "video" / "mediapipe_samples" / "hand_landmarker_test_video.mp4"
CLINIC, CLINICIAN = "Riverside Hand Clinic", "Dr Ada Moreau"
SHOTS = Path(os.environ.get("VRMI_SHOTS", "")) if os.environ.get("VRMI_SHOTS") else None

pytestmark = pytest.mark.skipif(shutil.which("node") is None or not Path(CHROMIUM).exists(),
                                reason="needs node and Chromium")


class Clinic:
    """A ClinicServer on its own event loop thread, with a clinician, and visits made for the
    tests: each run of the page is a new browser, so each needs its own invitation."""

    def __init__(self, data: Path) -> None:
        self.loop = asyncio.new_event_loop()
        threading.Thread(target=self.loop.run_forever, daemon=True).start()
        self.server = ClinicServer(ClinicConfig(data=data, port=0, quic=False))
        self.port = self.call(self.server.start())
        # What each video's upload asked of its job (the page's hand length), and what the
        # tests add: the texture off (seconds, not minutes, on this CPU), the hand asked for.
        self.asked: list[dict] = []
        self.extra: list[dict] = []
        # Set by a test: the next video, once whole, is not listed to the device as received
        # (its receipt undone), as if the clinic had lost it; the page must send it again.
        self.unlist_next = False
        queue = self.server.video_uploaded

        async def video_uploaded(recording_id: str, options: dict) -> dict:
            self.asked.append(options)
            if self.unlist_next:
                self.unlist_next = False
                self.unlist(recording_id)
            extra = self.extra.pop(0) if self.extra else {}
            return await queue(recording_id, options | {"texture": False} | extra)

        self.server.video_uploaded = video_uploaded
        self.base = self.server.base_url
        with self.server.clinic.db.session() as s:
            self.clinician = accounts.add_clinician(s, "ada", CLINICIAN, PASSWORD).id
            s.add(schema.Setting(key="clinic_name", value={"name": CLINIC}))

    def unlist(self, recording_id: str) -> None:
        with self.server.clinic.db.session() as s:
            r = s.get_one(schema.Recording, recording_id)
            s.execute(sa.update(schema.Upload).where(
                schema.Upload.visit_id == r.visit_id, schema.Upload.sha256 == r.sha256).values(sha256=None))

    def call(self, coro, timeout_s: float = 30):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout_s)

    def invite(self, protocol: str = "standard") -> tuple[str, str]:
        """A new patient's visit and its invitation -> (visit id, the link's secret)."""
        with self.server.clinic.db.session() as s:
            ada = s.get_one(schema.Clinician, self.clinician)
            p = visits.create_patient(s, self.server.clinic.sealer, ada, reference="MRN-7")
            v = visits.create_visit(s, ada, p.id, protocol=protocol)
            secret, _ = invitations.issue_invitation(s, v, 3600, actor="clinician:1")
            return v.id, secret

    def joins(self) -> int:
        with self.server.clinic.db.session() as s:
            return s.scalar(sa.select(sa.func.count()).select_from(schema.AuditEvent).where(
                schema.AuditEvent.action == "redeem_invitation"))

    async def clinician_view(self, visit_id: str) -> dict:
        """GET /api/visits/ID as the signed-in clinician sees it."""
        pin = aiohttp.Fingerprint(bytes.fromhex(self.server.relay.fingerprint))
        async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as http:
            async with http.post(self.base + "/api/signin", ssl=pin,
                                 json={"username": "ada", "password": PASSWORD}) as r:
                assert r.status == 200, await r.text()
            async with http.get(f"{self.base}/api/visits/{visit_id}", ssl=pin) as r:
                return await r.json()

    def close(self) -> None:
        self.call(self.server.stop())
        self.loop.call_soon_threadsafe(self.loop.stop)


@pytest.fixture(scope="module")
def clinic(tmp_path_factory):
    for need in (MEDIAPIPE / "hands.js", TUS_JS):
        if not need.is_file():
            pytest.skip(f"{need} is not installed: run `npm ci`")
    c = Clinic(tmp_path_factory.mktemp("clinic"))
    yield c
    c.close()


@pytest.fixture(scope="module")
def videos(tmp_path_factory) -> dict[str, Path]:
    """Fake cameras (.y4m, looped by Chromium) from the real hand video: the open hand
    (2.5 to 5.5 s) at 1280x720 (MediaPipe on SwiftShader starves the recorder of
    frames: larger ones keep the video several TLS records long, so a cut can fall inside
    it), the same made dark, and a corner of it with no hand (the shirt)."""
    if not VIDEO.is_file():
        pytest.skip(f"{VIDEO} is missing")
    return make_cameras(tmp_path_factory.mktemp("camera"))


def make_cameras(out: Path) -> dict[str, Path]:
    filters = {"hd": "fps=10,scale=1280:720", "dark": "fps=10,lutyuv=y=val*0.12",
               "nohand": "fps=10,crop=280:158:360:0,scale=640:360"}
    paths = {}
    for name, vf in filters.items():
        paths[name] = out / f"{name}.y4m"
        subprocess.run(["ffmpeg", "-loglevel", "error", "-y", "-ss", "2.5", "-t", "3", "-i", str(VIDEO),
                        "-vf", vf, "-pix_fmt", "yuv420p", str(paths[name])], check=True)
    return paths


@pytest.fixture(scope="module")
def cards(tmp_path_factory) -> dict[str, Path]:
    """Fake cameras of a real photo (FreiHAND's open palm, test_capture_card's) with a bank
    card composited beside the hand at the scale at which it is CARD_MM long, and without."""
    import cv2
    import numpy as np

    from test_capture_card import TRUE_MM, real_photo, with_card

    image, keypoints = real_photo()
    scale = np.linalg.norm(keypoints[12] - keypoints[0]) / TRUE_MM
    out, paths = tmp_path_factory.mktemp("cards"), {}
    for name, picture in (("card", with_card(image, scale, (1100, 300), 8.0)), ("bare", image)):
        cv2.imwrite(str(out / f"{name}.png"), picture)
        paths[name] = out / f"{name}.y4m"
        subprocess.run(["ffmpeg", "-loglevel", "error", "-y", "-loop", "1", "-i", str(out / f"{name}.png"),
                        "-t", "2", "-vf", "fps=10", "-pix_fmt", "yuv420p", str(paths[name])], check=True)
    return paths


def drive(plan: dict, on_signal=None, timeout_s: float = 170) -> dict:
    """Run the driver over plan; a {signal: NAME} step calls on_signal(NAME, stats) before it
    goes on."""
    proc = subprocess.Popen(["node", str(DRIVER), json.dumps(plan)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    timer = threading.Timer(timeout_s, proc.kill)
    timer.start()
    out: dict = {}
    try:
        assert proc.stdout is not None and proc.stdin is not None
        for line in proc.stdout:
            message = json.loads(line)
            if "signal" not in message:
                out = message
                continue
            assert on_signal is not None, message
            on_signal(message["signal"], message["s"])
            proc.stdin.write("go\n")
            proc.stdin.flush()
        stderr = proc.stderr.read() if proc.stderr else ""
        proc.wait()
    finally:
        timer.cancel()
        proc.kill()
    assert proc.returncode == 0, f"{out.get('error')}\n{stderr}"
    assert out["pageErrors"] == [], out["pageErrors"]
    return out


def until_true(test, timeout_s: float = 60) -> None:
    end = time.monotonic() + timeout_s
    while not test():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.05)


def shot(tmp_path: Path, name: str) -> str:
    return str((SHOTS or tmp_path) / f"{name}.png")


def test_page_modules_in_node():
    r = subprocess.run(["node", "--test", str(REPO / "tests" / "js" / "patient_modules.test.mjs")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_every_reason_a_job_fails_for_has_plain_words_in_each_table():
    from vrmi.clinic.jobwork import REASONS

    for table in ("en", "fr"):
        words = (REPO / "src" / "vrmi" / "web" / "patient" / "strings" / f"{table}.js").read_text()
        missing = [code for code in REASONS if f"  reason_{code}: '" not in words]
        assert missing == [], (table, missing)


@pytest.mark.parametrize(("video", "advice"), [("dark", "guideDark"), ("nohand", "guideNoHand")])
def test_guidance_follows_the_picture(clinic, videos, tmp_path, video, advice):
    _, secret = clinic.invite()
    out = drive({"video": str(videos[video]), "phone": False, "allowCamera": True, "steps": [
        {"goto": f"{clinic.base}/join#invite={secret}"},
        {"until": "s.screen === 'consent'"},
        {"tap": "#consent-yes"},
        {"until": "s.screen === 'capture' && s.detections >= 2", "timeout_ms": 90_000,
         "shot": shot(tmp_path, video)},
    ]})
    assert out["stats"][-1]["advice"] == advice


def test_refusals_a_reload_and_a_blocked_camera(clinic, videos, tmp_path):
    """An invitation another device redeemed: 409 and a clear page, nothing of the visit; a
    reload after joining uses the stored device credential (no second join); the camera
    refused: a page saying what to do."""
    _, spent = clinic.invite()
    with clinic.server.clinic.db.session() as s:
        invitations.redeem(s, spent, "127.0.0.1")  # another device, first
    visit_id, secret = clinic.invite()
    before = clinic.joins()
    out = drive({"video": str(videos["dark"]), "phone": True, "allowCamera": False, "steps": [
        {"goto": f"{clinic.base}/join#invite={spent}&fp=AB:CD"},
        {"until": "s.screen === 'error'", "shot": shot(tmp_path, "used")},
        {"goto": f"{clinic.base}/join#invite={secret}"},
        {"until": "s.screen === 'consent'"},
        {"goto": f"{clinic.base}/join#invite={secret}"},  # the link again, after joining
        {"until": "s.screen === 'consent'"},
        {"reload": True},
        {"until": "s.screen === 'consent'"},
        {"tap": "#consent-yes"},
        {"until": "s.screen === 'camera'", "shot": shot(tmp_path, "denied")},
    ]})
    used, denied = out["stats"][1], out["stats"][-1]
    assert used["errorKey"] == "errorUsed" and used["visit"] is None
    # The link again and the reload found the visit with the stored credential: one join.
    assert clinic.joins() == before + 1
    assert out["stats"][3]["visit"] == out["stats"][7]["visit"] == visit_id
    assert denied["cameraProblem"] == "Denied" and denied["detections"] == 0


def test_phone_capture_recorded_and_sent_through_a_cut_and_a_reload(clinic, videos, tmp_path):
    """On a phone: consent before the camera, the hand drawn, the palm step (the visit's
    protocol) recorded; the palm photo and the video go with tus through a TCP proxy that the
    test cuts while the photo is on its way; the page is reloaded, finds what is left to send and
    resumes from the server's offset; the clinician's API shows the video, its size and
    SHA-256 those the page recorded."""
    visit_id, secret = clinic.invite("palm")
    outage = Outage(clinic.loop, clinic.port)
    base = f"https://127.0.0.1:{outage.url_port}"
    received: dict[str, int] = {}

    def on_signal(name: str, s: dict) -> None:
        if name == "slow":  # what is left to send takes ~16 s, whatever its size
            send = s["send"] if s else {"total": 0, "doneBytes": 0}
            left = send["total"] - send["doneBytes"]
            outage.up_rate = max(2048, left / 16) if left else 8192
        elif name == "cut":  # once the server has two fifths of the first item, the photo: the
            # video may be one TLS record here (the recorder starved by MediaPipe on SwiftShader)
            first = s["send"]["items"][0]
            until_true(lambda: clinic.server.tus.received >= 0.4 * first["size"])
            outage.cut()
            assert clinic.server.tus.received < first["size"], "sent before the cut"
        else:
            outage.restore()
        received[name] = clinic.server.tus.received

    try:
        out = drive({"video": str(videos["hd"]), "phone": True, "allowCamera": True, "steps": [
            # The client's uplink slowed so that the test cuts it halfway: 8 KB/s until the
            # sizes are known (MediaPipe on SwiftShader starves the recorder here: the video
            # is tens of kB; a phone's is MBs), then what is left in ~16 s.
            {"signal": "slow"},
            {"goto": f"{base}/join#invite={secret}&fp=AB:CD"},
            {"until": "s.screen === 'consent'", "shot": shot(tmp_path, "consent")},
            {"tap": "#consent-yes"},
            {"until": "s.screen === 'capture' && s.hand", "timeout_ms": 90_000,
             "shot": shot(tmp_path, "capture")},
            {"until": "s.screen === 'length' && s.send.phase === 'sending' && s.send.total > 0",
             "timeout_ms": 120_000},
            {"signal": "slow", "shot": shot(tmp_path, "sending")},
            {"tap": "#length-average"},
            {"until": "s.send.phase === 'sending'", "timeout_ms": 60_000},  # the photo goes first
            {"signal": "cut"},
            {"until": "s.send.phase === 'waiting'", "timeout_ms": 20_000, "shot": shot(tmp_path, "waiting")},
            {"signal": "restore"},
            {"reload": True},
            {"until": "s.screen === 'done' && ['sending', 'done'].includes(s.send.phase)",
             "timeout_ms": 30_000, "shot": shot(tmp_path, "resumed")},
            {"until": "s.send.phase === 'done'", "timeout_ms": 120_000, "shot": shot(tmp_path, "received")},
        ]}, on_signal, timeout_s=400)
    finally:
        outage.close()
    consent, capture, done = out["stats"][2], out["stats"][4], out["stats"][-1]
    assert out["stats"][10]["send"]["phase"] == "waiting"  # told the connection was lost
    assert consent["visit"] == visit_id and consent["detections"] == 0  # no camera before consent
    assert capture["hand"] and capture["advice"] != "guideNoHand"
    sent = {i["kind"]: i for i in out["stats"][5]["send"]["items"]}
    assert set(sent) == {"palm_photo", "video"}, sent
    video, total = sent["video"], sum(i["size"] for i in sent.values())
    after = clinic.server.tus.received - received["restore"]
    print(f"recorder {capture['recorderType']}, video {video['size']} bytes; sent after the "
          f"reload {after} of {total}; upload_resume_ok {0 < after < total}")
    assert 0 < after < total  # resumed from the server's offset, not from the start
    view = clinic.call(clinic.clinician_view(visit_id))
    recs = {r["kind"]: r for r in view["recordings"]}
    assert set(recs) - {"live"} == {"palm_photo", "video"}  # live: the doctor's live view, kept
    for kind, item in sent.items():
        assert (recs[kind]["size"], recs[kind]["sha256"]) == (item["size"], item["sha256"]), kind
    with clinic.server.clinic.db.session() as s:  # one upload each: resumed, never begun again
        kinds = s.scalars(sa.select(schema.Upload.kind).where(schema.Upload.visit_id == visit_id,
                                                              schema.Upload.kind != "live"))
        assert sorted(kinds) == ["palm_photo", "video"]
    assert done["screen"] == "done" and done["send"]["percent"] == 100
    data = clinic.call(clinic.server.read_object(
        clinic_object(clinic, recs["video"]["id"])))
    assert hashlib.sha256(data).hexdigest() == video["sha256"]
    if SHOTS:
        (SHOTS / "capture.webm").write_bytes(data)


def clinic_object(clinic: Clinic, recording_id: str) -> str:
    with clinic.server.clinic.db.session() as s:
        return s.get_one(schema.Recording, recording_id).object_key


def test_stop_and_delete_while_sending(clinic, videos, tmp_path):
    """Stop and delete while the capture is being sent: the page deletes its copy and tells the
    server to delete what it has of the upload under way (tus termination), at once."""
    visit_id, secret = clinic.invite("palm")
    outage = Outage(clinic.loop, clinic.port)
    outage.up_rate = 8192  # slow enough that the sending is still under way when stopped

    def on_signal(name: str, s: dict) -> None:
        outage.up_rate = 1024

    try:
        out = drive({"video": str(videos["hd"]), "phone": False, "allowCamera": True, "steps": [
            {"goto": f"https://127.0.0.1:{outage.url_port}/join#invite={secret}"},
            {"until": "s.screen === 'consent'"},
            {"tap": "#consent-yes"},
            {"until": "s.screen === 'length' && s.send.phase === 'sending' && s.send.total > 0",
             "timeout_ms": 150_000},
            {"signal": "slower"},
            {"tap": "#stop"},
            {"until": "s.screen === 'deleted'", "timeout_ms": 30_000, "shot": shot(tmp_path, "deleted")},
        ]}, on_signal, timeout_s=300)
    finally:
        outage.close()
    assert out["stats"][-1]["send"]["phase"] == "deleted"
    with clinic.server.clinic.db.session() as s:
        unfinished = s.scalars(sa.select(schema.Upload.id).where(
            schema.Upload.visit_id == visit_id, schema.Upload.sha256.is_(None))).all()
        kinds = s.scalars(sa.select(schema.Recording.kind).where(schema.Recording.visit_id == visit_id)).all()
        deleted = s.scalars(sa.select(schema.AuditEvent.detail).where(
            schema.AuditEvent.visit_id == visit_id, schema.AuditEvent.action == "upload_deleted")).all()
    assert unfinished == [] and "video" not in kinds and len(deleted) >= 1, (unfinished, kinds, deleted)


def watch_live(clinic: Clinic, visit_id: str, wants: dict, fetch: tuple[str, ...] = (),
               timeout_s: float = 90):
    """A doctor watching the visit's room (started first, on the clinic's loop): reads until
    each of wants (name -> pred(kind, value), in turn) holds, keeping the value by its name,
    then fetches the room's blobs named in fetch (their bytes by name); stays until leave is
    set (the page sends only while a doctor watches). -> (seen, leave, the watch's future)."""
    from test_streaming_server import until as doctor_until

    token = clinic.server.clinic.grants.issue(visit_id, "doctor", 600)
    seen: dict = {}
    leave = asyncio.Event()

    async def watch() -> None:
        pin = aiohttp.Fingerprint(bytes.fromhex(clinic.server.relay.fingerprint))
        async with aiohttp.ClientSession() as http:
            ws = await http.ws_connect(f"wss://127.0.0.1:{clinic.port}/ws/doctor", ssl=pin,
                                       protocols=("vrmi.1", f"bearer.{token}"))
            for name, pred in wants.items():
                seen[name] = await doctor_until(ws, pred, timeout_s)
            for blob in fetch:
                r = await http.get(f"{clinic.base}/api/room/blob/{blob}", ssl=pin,
                                   headers={"Authorization": f"Bearer {token}"})
                seen[blob] = await r.read()
            await asyncio.wait_for(leave.wait(), 300)
            await ws.close()

    return seen, leave, asyncio.run_coroutine_threadsafe(watch(), clinic.loop)


def test_live_the_doctor_gets_the_hand_the_page_detects(clinic, videos, tmp_path):
    """The page sends its landmarks while the patient follows the steps and a doctor watches
    (the server's pongs say so); the server fits the hand to them and the doctor gets tracked
    pose frames."""
    visit_id, secret = clinic.invite()
    seen, leave, watching = watch_live(clinic, visit_id, {
        "state": lambda k, m: k == "state" and m["stream"], "pose": lambda k, p: k == "pose" and p.tracked})
    out = drive({"video": str(videos["hd"]), "phone": False, "allowCamera": True, "steps": [
        {"goto": f"{clinic.base}/join#invite={secret}"},
        {"until": "s.screen === 'consent'"},
        {"tap": "#consent-yes"},
        {"until": "s.liveSent >= 6", "timeout_ms": 120_000},
    ]}, timeout_s=300)
    clinic.loop.call_soon_threadsafe(leave.set)
    watching.result(180)
    assert out["stats"][-1]["liveSent"] >= 6
    assert seen["state"]["stream"]["side"] in ("right", "left")
    assert len(seen["pose"].quats) == len(seen["state"]["stream"]["moving"])
    # One hand in view: one-hand pose frames, as before both hands were sent.
    assert seen["pose"].second is None
    assert clinic.server.fits.step_ms, "the server fitted nothing"


def asked_since(clinic: Clinic, since: int, uploads: list[str]) -> list[dict]:
    """The options the videos uploaded since the since-th asked of their jobs. The page says
    "sent" only once the clinic lists the video whole, and its job is asked before the upload's
    last answer: so they are asked by now. uploads: the page's tus requests, shown on a failure."""
    asked = clinic.asked[since:]
    assert asked, f"no job asked of the video the page sent: {uploads}"
    return asked


def recorded(stats: dict) -> str:
    """What the page's recorder gave, for a failure's message."""
    return (f"recorder {stats['recorderType']} (error {stats['recorderError']}), "
            f"{stats['videoBytes']} bytes, send {stats['send']}")


def upload_options(clinic: Clinic, visit_id: str) -> list[dict]:
    with clinic.server.clinic.db.session() as s:
        return list(s.scalars(sa.select(schema.Upload.options).where(
            schema.Upload.visit_id == visit_id, schema.Upload.kind == "video")))


def to_the_card(clinic: Clinic, camera: Path, tmp_path: Path, name: str,
                then: list[dict]) -> tuple[str, list[dict], list[str]]:
    """A visit of one step (spread the fingers: the still photo does it), then the card's
    screen, its photo taken and measured, then the steps then -> (visit id, the stats, the
    page's upload requests)."""
    visit_id, secret = clinic.invite("spread")
    out = drive({"video": str(camera), "phone": True, "allowCamera": True, "steps": [
        {"goto": f"{clinic.base}/join#invite={secret}"},
        {"until": "s.screen === 'consent'"},
        {"tap": "#consent-yes"},
        {"until": "s.screen === 'length'", "timeout_ms": 120_000, "shot": shot(tmp_path, f"{name}-length")},
        {"tap": "#length-card"},
        {"until": "s.screen === 'card' && s.cardHand", "timeout_ms": 90_000,
         "shot": shot(tmp_path, f"{name}-card")},
        {"tap": "#card-take"},
        {"until": "s.card !== null", "timeout_ms": 60_000, "shot": shot(tmp_path, f"{name}-measured")},
        *then,
    ]}, timeout_s=300)
    return visit_id, out["stats"], out["uploads"]


def test_the_card_measures_the_hand_and_the_length_goes_with_the_video(clinic, cards, tmp_path):
    """The card beside the hand: the server measures the hand from the page's photo and
    landmarks, about as long as the composite was drawn for; that length goes with the video
    to its job; the done screen says so, and that the one-step protocol took no photo."""
    from test_capture_card import TRUE_MM

    before = list(clinic.asked)
    visit_id, stats, uploads = to_the_card(clinic, cards["card"], tmp_path, "card", [
        {"until": "s.send.phase === 'done'", "timeout_ms": 60_000, "shot": shot(tmp_path, "card-done")}])
    answer, done = stats[-2]["card"], stats[-1]
    assert answer["found"] is True and answer["hand_length_mm"] == pytest.approx(TRUE_MM, rel=0.04), answer
    assert done["screen"] == "done" and done["length"] == {"mm": answer["hand_length_mm"], "source": "card"}
    assert done["doneKey"] == "doneVideo"  # the protocol took no photo, and the page says so
    assert done["videoBytes"] and done["send"]["items"], recorded(done)
    assert asked_since(clinic, len(before), uploads) == [{"hand_length_mm": answer["hand_length_mm"]}]


def test_no_card_in_the_photo_is_said_plainly_and_the_average_used(clinic, cards, tmp_path):
    """No card: the patient is told and the average is used. And the page says "sent" only of
    what the clinic lists as received: the video it does not list is sent again."""
    before = list(clinic.asked)
    clinic.unlist_next = True
    try:
        visit_id, stats, uploads = to_the_card(clinic, cards["bare"], tmp_path, "nocard", [
            {"tap": "#card-average"},
            {"until": "s.send.phase === 'done'", "timeout_ms": 60_000,
             "shot": shot(tmp_path, "nocard-done")}])
    finally:
        clinic.unlist_next = False  # not left for another test's upload
    told, done = stats[-3], stats[-1]
    assert told["card"] == {"found": False, "reason": "no_card"} and told["screen"] == "card"
    assert done["length"] == {"mm": None, "source": "no-card"}
    assert done["videoBytes"] and done["send"]["resent"] == 1, (recorded(done), uploads)
    assert uploads.count("POST /api/device/uploads/ offset -") == 2, uploads
    # Both uploads asked a job with the model's average ("relative" sizes).
    assert asked_since(clinic, len(before), uploads) == [{}, {}]


def side_in(video: Path) -> str:
    """The hand the job will find in the test video (MediaPipe on its middle frame)."""
    import cv2

    from vrmi.pose.detector import HandDetector

    cap = cv2.VideoCapture(str(video))
    cap.set(cv2.CAP_PROP_POS_MSEC, 4000)
    ok, image = cap.read()
    cap.release()
    hand = HandDetector(video=False).detect(image) if ok else None
    assert hand is not None
    return hand.side


def test_the_processing_reaches_the_page_and_a_failure_is_recorded_again(clinic, videos, tmp_path):
    """The done screen follows the clinic's job: the recording fails for a real reason (the
    clinic asks for the other hand; or too short: MediaPipe on SwiftShader starves the recorder
    here), shown in the clinician's words, with a button that starts the capture again, from
    its first step. The palm-only protocol: the page says the palm's photo was taken, not both."""
    found = side_in(VIDEO)
    clinic.extra[:] = [{"side": "left" if found == "right" else "right"}]
    visit_id, secret = clinic.invite("palm")
    out = drive({"video": str(videos["hd"]), "phone": True, "allowCamera": True, "steps": [
        {"goto": f"{clinic.base}/join#invite={secret}"},
        {"until": "s.screen === 'consent'"},
        {"tap": "#consent-yes"},
        {"until": "s.screen === 'length'", "timeout_ms": 150_000},
        {"fill": "#length", "text": "176"},
        {"tap": "#length-form button[type=submit]"},
        {"until": "s.jobKey === 'jobFailedAgain'", "timeout_ms": 150_000,
         "shot": shot(tmp_path, "job-failed")},
        {"tap": "#job-again"},
        {"until": "s.screen === 'capture'", "timeout_ms": 60_000, "shot": shot(tmp_path, "job-again")},
    ]}, timeout_s=400)
    failed, again = out["stats"][6], out["stats"][-1]
    assert failed["job"]["state"] == "failed" and failed["job"]["reason"] in ("wrong_hand", "too_short")
    assert failed["doneKey"] == "donePalm" and failed["length"] == {"mm": 176, "source": "user-hand-length"}
    (first,) = clinic.call(clinic.clinician_view(visit_id))["jobs"]
    assert first["error"] == failed["job"]["error"] and first["reason"] == failed["job"]["reason"]
    print(f"the job failed: {first['reason']}")
    # The capture began again (the until above saw its screen; its one palm step may be done at
    # its first look, the video being still good, and the page on to the next screen): the
    # failure's notice is gone with the old recording.
    assert again["screen"] in ("capture", "done") and (again["job"], again["jobKey"]) == (None, None)
    assert upload_options(clinic, visit_id) == [{"hand_length_mm": 176.0}]


def test_expired_and_revoked_invitations_and_no_camera(clinic, tmp_path):
    """An expired invitation and a withdrawn one: a clear page each, nothing of the visit shown
    (the used one: test_refusals_a_reload_and_a_blocked_camera); a device with no camera at
    all: a page saying to open the link on one that has one."""
    from datetime import timedelta

    _, expired = clinic.invite()
    _, revoked = clinic.invite()
    _, secret = clinic.invite()
    with clinic.server.clinic.db.session() as s:
        for token, change in ((expired, {"expires_at": schema.utcnow() - timedelta(minutes=1)}),
                              (revoked, {"revoked_at": schema.utcnow()})):
            s.execute(sa.update(schema.Invitation).where(
                schema.Invitation.token_hash == hashlib.sha256(token.encode()).hexdigest()).values(**change))
    out = drive({"video": None, "noCamera": True, "phone": True, "allowCamera": True, "steps": [
        {"goto": f"{clinic.base}/join#invite={expired}"},
        {"until": "s.screen === 'error'", "shot": shot(tmp_path, "expired")},
        {"goto": f"{clinic.base}/join#invite={revoked}"},
        {"until": "s.screen === 'error' && s.errorKey === 'errorRevoked'", "shot": shot(tmp_path, "revoked")},
        {"goto": f"{clinic.base}/join#invite={secret}"},
        {"until": "s.screen === 'consent'"},
        {"tap": "#consent-yes"},
        {"until": "s.screen === 'camera'", "shot": shot(tmp_path, "nocamera")},
    ]})
    stats = out["stats"]
    assert (stats[1]["errorKey"], stats[1]["visit"]) == ("errorExpired", None)
    assert (stats[3]["errorKey"], stats[3]["visit"]) == ("errorRevoked", None)
    assert stats[-1]["cameraProblem"] == "None"
