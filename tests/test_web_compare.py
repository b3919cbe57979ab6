"""Side by side (#17 item 5), in headless Chromium on the clinic's server: a patient with a
right hand's visit (A, the one opened), a left hand's follow-up (B) and an upload whose
recording is broken, each sent by the patient's device (the real Publisher) with its own
hand model, texture and recording; both recordings' measures stored. The clinician opens A,
asks to compare with the broken one (a clear message, A plays on), then with B: both hands
drawn side by side, each in its half wearing its texture, B mirrored as a right hand; played
in sync by their own time; aligned on a chosen moment (a measure's maximum, B's own scrub and
frame steps), B moving against A as chosen; the difference table as the API serves the
measures; back to one hand. Screenshots are checked by their pixels (VRMI_SHOTS=dir keeps them).
The measures route itself (access, audit) is tested on both databases."""

from __future__ import annotations

import asyncio
import math
import os
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa
from PIL import Image

from test_clinic_server import Browser, add_clinician, browser_session, new_visit, run
from test_hardening_page import Page, only_reported
from test_web_clinic import PASSWORD, clinic  # noqa: F401 (fixture)
from test_web_doctor import pytestmark  # noqa: F401 (skip mark)
from test_web_workspace import VIEW, foreground, moving_hand_recording
from vrmi.clinic import invitations, measurements, schema, visits
from vrmi.hand.articulation import build_articulation
from vrmi.hand.model import HandShape
from vrmi.pipeline.handmodel import model_glb, stream_info
from vrmi.pipeline.upload import recording_blob
from vrmi.records import PoseFrame
from vrmi.streaming.invitation import parse_invitation, redeem, tls_for
from vrmi.streaming.publisher import Publisher

B_FRAMES = 90  # 3 s at 30 Hz
CURL = 1.2  # radians, the fingers' curl at each recording's end
TEXTURE_A, TEXTURE_B = (110, 200, 110), (110, 140, 235)  # greenish, bluish: told apart by hue


def curling_frames(hand, n: int, curl: float = CURL) -> list[PoseFrame]:
    """n frames at 30 Hz, the fingers curling from straight to curl at an even pace, the wrist
    still: a frame's time is read back from the pose drawn."""
    frames = []
    for i in range(n):
        a = curl * i / (n - 1)
        quats = np.tile([math.sin(a / 2), 0.0, 0.0, math.cos(a / 2)], (hand.num_joints, 1))
        quats[0] = [0.0, 0.0, 0.0, 1.0]
        frames.append(PoseFrame(i, i / 30, True, 1.0, quats, np.array([0.0, 0.05, 0.4])))
    return frames


def curling(hand, n: int) -> bytes:
    """curling_frames as a recording blob."""
    return recording_blob(curling_frames(hand, n), build_articulation(hand).moving_joints)


def texture_png(colour, tmp_path: Path, name: str) -> bytes:
    path = tmp_path / f"{name}.png"
    Image.new("RGBA", (64, 64), (*colour, 255)).save(path)
    return path.read_bytes()


def upload(server, tmp_path, pid: str, protocol: str, hand, blobs: dict[str, bytes]) -> str:
    """A visit of the patient whose device sends the hand's stream and blobs -> its id."""
    with server.clinic.db.session() as s:
        moreau = s.scalar(sa.select(schema.Clinician).where(schema.Clinician.username == "moreau"))
        v = visits.create_visit(s, moreau, pid, protocol=protocol)
        secret, _ = invitations.issue_invitation(s, v, 3600, actor="system")
        vid = v.id

    async def device():
        inv = parse_invitation(server.invite_link(secret))
        tls = tls_for(inv)
        pub = Publisher(await redeem(inv, tls, devices=tmp_path / f"phone-{vid}"), tls)
        pub.set_stream(stream_info(hand, build_articulation(hand), 30.0))
        task = asyncio.create_task(pub.run())
        for name, data in blobs.items():
            await asyncio.wait_for(pub.publish_blob(name, data), 30)
        pub.stop()
        await task

    asyncio.run(device())
    return vid


def measures_doc(arc: float, max_s: float, low: bool) -> dict:
    """A measures.json document as vrmi measure writes it, cut to what the table reads."""
    rom = {"status": "ok", "min_deg": 3.0, "max_deg": 3.0 + arc, "arc_deg": arc, "max_time_s": max_s,
           "low_confidence": False}
    thumb = {**rom, "arc_deg": arc / 2, "max_time_s": None, "low_confidence": low}
    return {"format": "vrmi.measures/1",
            "rom": {"index_pip_flexion": rom,
                    "thumb_ip_flexion": thumb},
            "tam": {"index": {"tam_deg": 2 * arc, "grade": "fair", "low_confidence": False}},
            "tremor": {"index": {"status": "not measurable", "reason": "below 4 s of unbroken tracking"}},
            "tapping": {"status": "not enough data", "reason": "fewer than 3 taps"},
            "span": {"span_mm": 150.0 + arc, "relative": True},
            "opposition": {"score": 6, "time_s": 1.0},
            "dimensions": {"hand_length_mm": 170.0, "relative": True}}


def store(server, vid: str, doc: dict) -> str:
    """doc stored as the measures of the visit's recording -> the recording's id."""
    with server.clinic.db.session() as s:
        visit = s.get(schema.Visit, vid)
        rid = s.scalar(sa.select(schema.Recording.id).where(schema.Recording.visit_id == vid,
                                                            schema.Recording.kind == "recording"))
        measurements.store_measures(s, visit, rid, doc, actor="system")
    return rid


def patient_with_three_visits(server, tmp_path, right_hand, left_hand) -> dict:
    with server.clinic.db.session() as s:
        moreau = s.scalar(sa.select(schema.Clinician).where(schema.Clinician.username == "moreau"))
        pid = visits.create_patient(s, server.clinic.sealer, moreau, reference="MRN-9", name="Ada L").id
    glb = lambda hand: model_glb(hand, HandShape(np.zeros(hand.num_betas)))  # noqa: E731
    a = upload(server, tmp_path, pid, "right hand", right_hand, {
        "model": glb(right_hand), "texture": texture_png(TEXTURE_A, tmp_path, "a"),
        "recording": moving_hand_recording(right_hand)})
    b = upload(server, tmp_path, pid, "left hand, follow-up", left_hand, {
        "model": glb(left_hand), "texture": texture_png(TEXTURE_B, tmp_path, "b"),
        "recording": curling(left_hand, B_FRAMES)})
    upload(server, tmp_path, pid, "broken upload", left_hand, {
        "model": glb(left_hand), "recording": b"\xff" * 300})
    return {"a": a, "b": b, "rec_a": store(server, a, measures_doc(80.0, 1.0, low=False)),
            "rec_b": store(server, b, measures_doc(95.0, 2.5, low=True))}


def curl_of(quat) -> float:
    """The fingers' curl (radians) of a driven finger bone's quaternion [x, y, z, w]."""
    return 2 * math.atan2(quat[0], quat[3])


def b_time_s(s) -> float:
    """B's recording time (s) as its pose says: the curl grows evenly over its 90 frames."""
    return curl_of(s["compare"]["boneQuats"][1]) / CURL * (B_FRAMES - 1) / 30


def settled_shot(page, path: Path) -> dict:
    """The canvas alone (the panel folded) once the view has caught up with the hands."""
    s = page.ask(click="#panel summary")["stats"]
    page.until(f"s.rendered > {s['rendered'] + 60}")
    s = page.ask(shot=str(path))["stats"]
    page.ask(click="#panel summary")
    return s


def signed_in(clinic, vid: str, patient: str) -> Page:  # noqa: F811
    """The doctor's page signed in as the fixture's clinician (the patient's reference in its
    list), then reloaded on visit vid, which it opens."""
    page = Page(clinic.base_url + f"/#visit={vid}")
    page.ask(viewport=list(VIEW))
    page.until("s.server === 'sign in, then open a visit'")
    page.ask(fill={"#signin-user": "moreau", "#signin-password": PASSWORD},
             click="#signin button[type=submit]")
    page.ask(text="#patients", expect=patient)
    page.ask(reload=True)
    return page


def test_side_by_side(clinic, tmp_path, right_hand, left_hand, monkeypatch):  # noqa: F811
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "patient-home"))
    shots = Path(os.environ.get("VRMI_SHOTS", tmp_path))
    shots.mkdir(parents=True, exist_ok=True)
    ids = patient_with_three_visits(clinic, tmp_path, right_hand, left_hand)
    page = signed_in(clinic, ids["a"], "MRN-9")
    try:
        page.until("s.modelLoads === 1 && s.recordingFrames === 60 && s.rendered > 30", 60)
        status = page.until("s.status.includes('recording')", 10)["status"]
        assert "no frames yet" not in status, status  # a recording shown waits for no live frame
        page.ask(text="#visits", expect="broken upload")

        # The broken recording: said plainly, and A plays on alone.
        page.ask(click='#visits .visit:has-text("broken upload") .compare')
        s = page.until("s.compareError !== null && s.compareError.includes('could not be shown')", 30)
        assert s["compare"] is None and "recording: frame 0" in s["compareError"], s["compareError"]
        page.ask(text="#compare-error", expect="the first recording plays on alone",
                 shot=str(shots / "c0-broken.png"))
        # The status line says it too (it is redrawn every tenth frame: waited for, not raced).
        page.until("s.status.includes('could not be shown')", 10)
        later = page.until(f"s.rendered > {s['rendered'] + 20} && s.elapsedUs !== {s['elapsedUs']}")
        assert not later["paused"] and later["handScreen"] is not None

        page.ask(click='#visits .visit:has-text("left hand") .compare')
        s = page.until("s.compare !== null && s.compare.rows.length > 0 && s.compareError === null", 30)
        assert s["compare"]["side"] == "left" and s["compare"]["flipped"], "a left hand shown as a right one"
        assert s["compare"]["textureInfo"]["width"] == 64
        check_drawn(page, shots)
        check_sync(page)
        check_alignment(page, shots)
        check_table(page, clinic, ids)
        page.ask(click="#compare-what", shot=str(shots / "c3-table.png"))  # the click scrolls to it
        page.ask(click="#compare-close")
        s = page.until("s.compare === null")
        s = settled_shot(page, shots / "c4-one-hand.png")
        x, _, _ = s["handScreen"]
        assert abs(x - VIEW[0] / 2) < 0.1 * VIEW[0], s["handScreen"]
        errors = page.errors()
    finally:
        page.close()
    # The sign-in's 401; the broken recording, said on purpose.
    assert only_reported(errors, "status of 401", "could not be shown") == []


def check_drawn(page, shots):
    """Both hands drawn, each in its half, apart, each wearing its own texture."""
    page.ask(press="Space")  # paused: a still picture
    s = settled_shot(page, shots / "c1-side-by-side.png")
    xa, xb = s["handScreen"][0], s["compare"]["handScreen"][0]
    assert xa < VIEW[0] / 2 < xb, (xa, xb)
    mask = foreground(shots / "c1-side-by-side.png")
    mask[-60:] = False  # the status line
    rgb = np.asarray(Image.open(shots / "c1-side-by-side.png").convert("RGB")).astype(int)
    halves = [(slice(None), slice(0, VIEW[0] // 2)), (slice(None), slice(VIEW[0] // 2, None))]
    hues = []
    for half in halves:
        skin = mask[half] & (rgb[half].max(axis=2) > 90)  # the lit hand, not the labels' shade
        assert skin.sum() > 2000, "a hand is missing from its half"
        hues.append(rgb[half][skin].mean(axis=0))
    assert hues[0][1] > hues[0][2] + 30, f"A does not wear its (greenish) texture: {hues[0]}"
    assert hues[1][2] > hues[1][1] + 30, f"B does not wear its (bluish) texture: {hues[1]}"
    # Apart: an empty column between the two hands.
    cols = (mask & (rgb.max(axis=2) > 90)).any(axis=0)
    assert not cols[round(xa):round(xb)].all(), "the two hands overlap"


def check_sync(page):
    """By their own time: B at A's time from its start, both moving on."""
    s = page.ask(press="Space")["stats"]
    assert not s["paused"]
    seen = []
    for _ in range(5):
        s = page.until(f"s.rendered > {s['rendered'] + 8}")
        elapsed_b = s["compare"]["playUs"] - s["compare"]["firstUs"]
        assert elapsed_b == pytest.approx(s["elapsedUs"], abs=1), (elapsed_b, s["elapsedUs"])
        assert b_time_s(s) == pytest.approx(elapsed_b / 1e6, abs=0.02)
        seen.append(s["elapsedUs"])
    assert len(set(seen)) >= 4, seen


def check_alignment(page, shots):
    """On a measure's moment (index PIP maximum: A at 1.0 s, B at 2.5 s), then B moved on its own."""
    page.ask(click='#compare-table tr:has-text("index pip flexion") .align')
    s = page.until("s.paused && s.compare.sync === 'moment'")
    s = page.until(f"s.rendered > {s['rendered'] + 3}")
    assert s["playUs"] == pytest.approx(1.0e6, abs=1)
    assert s["compare"]["playUs"] == pytest.approx(2.5e6, abs=1)
    assert b_time_s(s) == pytest.approx(2.5, abs=0.02)
    s = page.ask(press="ArrowRight")["stats"]  # the player steps both, the offset kept
    s = page.until(f"s.rendered > {s['rendered'] + 3}")
    assert s["compare"]["playUs"] - s["playUs"] == pytest.approx(1.5e6, abs=2)
    assert b_time_s(s) == pytest.approx(2.5 + 1 / 30, abs=0.02)
    # B's own scrub: its middle against A where it stands; then one frame of B on.
    page.ask(fill={"#compare-b-scrub": "500"})
    s = page.until("s.rendered > 0")
    s = page.until(f"s.rendered > {s['rendered'] + 3}")
    middle = (B_FRAMES - 1) / 30 / 2
    assert s["playUs"] == pytest.approx(1.0e6 + 1e6 / 30, abs=2), "A stays where it was"
    assert b_time_s(s) == pytest.approx(middle, abs=0.02)
    page.ask(click="#compare-b-fwd")
    s = page.until("s.rendered > 0")
    s = page.until(f"s.rendered > {s['rendered'] + 3}")
    assert b_time_s(s) == pytest.approx(math.ceil(middle * 30 + 1e-6) / 30, abs=0.02)
    page.ask(text="#compare-offset", expect="with A's 00:01.0")
    settled_shot(page, shots / "c2-aligned.png")


def check_table(page, server, ids):
    """The table's figures are the API's measures of A and B, the low-confidence row flagged."""
    async def fetch():
        async with browser_session() as http:
            b = Browser(server, http)
            assert await b.sign_in("moreau", PASSWORD) == 200
            return [(await b.call("GET", f"/api/recordings/{ids[k]}/measures"))[1]
                    for k in ("rec_a", "rec_b")]

    api_a, api_b = ({m["kind"]: m["value"] for m in got["measures"]} for got in asyncio.run(fetch()))
    rows = {r["kind"]: r for r in page.until("s.rendered > 0")["compare"]["rows"]}
    fields = {"rom:index_pip_flexion": "arc_deg", "rom:thumb_ip_flexion": "arc_deg", "tam:index": "tam_deg",
              "span": "span_mm", "opposition": "score", "dimensions": "hand_length_mm"}
    for kind, field in fields.items():
        r = rows[kind]
        assert (r["a"], r["b"]) == (api_a[kind][field], api_b[kind][field]), r
        assert r["change"] == pytest.approx(api_b[kind][field] - api_a[kind][field])
        assert r["flagged"] == bool(api_a[kind].get("low_confidence") or api_b[kind].get("low_confidence"))
    assert rows["rom:thumb_ip_flexion"]["flagged"] and not rows["rom:index_pip_flexion"]["flagged"]
    assert rows["tapping"]["a"] is None and rows["tremor:index"]["b"] is None  # not measured: no figure
    text = page.ask(text="#compare-table", expect="index pip flexion range")["text"]
    assert "80.0" in text and "95.0" in text and "+15.0" in text and "⚠" in text


def test_recording_measures_route(tmp_path, database_url):
    """GET /api/recordings/ID/measures: what was stored, to the clinician who may see it, audited;
    another clinician is answered 404, as for a recording that does not exist."""
    async def body(server, b):
        add_clinician(server, "moreau")
        add_clinician(server, "other")
        assert await b.sign_in("moreau") == 200
        v = await new_visit(b)
        with server.clinic.db.session() as s:
            visit = s.get(schema.Visit, v["visit"]["id"])
            rid = visits.add_recording(s, visit, "recording", "upload", "k1", "0" * 64, 10, actor="system").id
            measurements.store_measures(s, visit, rid, measures_doc(70.0, 0.5, low=True), actor="system")
        status, got = await b.call("GET", f"/api/recordings/{rid}/measures")
        assert status == 200 and got["recording_id"] == rid
        by_kind = {m["kind"]: m for m in got["measures"]}
        assert by_kind["rom:index_pip_flexion"]["value"]["arc_deg"] == 70.0
        assert by_kind["rom:index_pip_flexion"]["t_us"] == 500_000
        assert by_kind["rom:thumb_ip_flexion"]["value"]["low_confidence"] is True
        with server.clinic.db.session() as s:
            actions = set(s.scalars(sa.select(schema.AuditEvent.action).where(
                schema.AuditEvent.recording_id == rid)))
        assert "view_recording" in actions
        async with browser_session() as http:
            other = Browser(server, http)
            assert await other.sign_in("other") == 200
            assert (await other.call("GET", f"/api/recordings/{rid}/measures"))[0] == 404
            assert (await other.call("GET", "/api/recordings/R-nosuch/measures"))[0] == 404
        async with browser_session() as http:
            assert (await Browser(server, http).call("GET", f"/api/recordings/{rid}/measures"))[0] == 401

    run(tmp_path, database_url, body)
