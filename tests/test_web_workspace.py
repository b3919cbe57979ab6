"""The doctor's workspace on the clinic's server, in headless Chromium (#17): a patient's
device uploads a recording (the real Publisher, through its redeemed invitation) whose hand
comes 38 cm towards the camera and 12 cm sideways as its fingers curl; the clinician signs
in, sees the visit's state and recordings, re-invites (a QR code), opens the visit on the
recording, steps frames, loops, mirrors, takes a screenshot, pins an annotation on a finger,
and after a reload finds it in place and moving with the skin. Screenshots are checked by
their pixels. Figures: page_frame_ms_p95 and annotation_anchor_error_px (printed)."""

from __future__ import annotations

import asyncio
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa
from PIL import Image

from test_hardening_page import Page, only_reported
from test_web_clinic import PASSWORD, clinic  # noqa: F401 (fixture)
from test_web_doctor import BACKGROUND, pytestmark  # noqa: F401 (skip mark)
from vrmi.clinic import annotations, invitations, schema, visits
from vrmi.hand.articulation import build_articulation
from vrmi.hand.model import HandShape
from vrmi.pipeline.handmodel import model_glb, stream_info
from vrmi.pipeline.upload import recording_blob
from vrmi.records import PoseFrame
from vrmi.streaming.invitation import parse_invitation, redeem, tls_for
from vrmi.streaming.publisher import Publisher

FRAMES = 60  # 2 s at 30 Hz
MARKER = (0xFF, 0x2B, 0xD6)  # the page's default marker colour
VIEW = (960, 640)


def moving_hand_recording(hand) -> bytes:
    """Fingers curling and the wrist coming 38 cm closer and 12 cm sideways over 2 s (as the
    phone video of the issue does)."""
    moving = build_articulation(hand).moving_joints
    frames = []
    for i in range(FRAMES):
        f = i / (FRAMES - 1)
        a = 1.2 * f
        quats = np.tile([math.sin(a / 2), 0.0, 0.0, math.cos(a / 2)], (hand.num_joints, 1))
        quats[0] = [0.0, 0.0, 0.0, 1.0]  # the wrist keeps its turn: the fingers curl
        frames.append(PoseFrame(i, i / 30, True, 1.0, quats, np.array([0.12 * f, 0.05, 0.45 - 0.38 * f])))
    return recording_blob(frames, moving)


def stored_visit(server, tmp_path, hand) -> tuple[str, str]:
    """A patient and visit of the fixture's clinician, and the patient's device uploading the
    hand's model and a recording -> (patient id, visit id)."""
    with server.clinic.db.session() as s:
        moreau = s.scalar(sa.select(schema.Clinician).where(schema.Clinician.username == "moreau"))
        p = visits.create_patient(s, server.clinic.sealer, moreau, reference="MRN-7", name="Ada L")
        v = visits.create_visit(s, moreau, p.id)
        secret, _ = invitations.issue_invitation(s, v, 3600, actor="system")
        pid, vid = p.id, v.id

    async def device():
        inv = parse_invitation(server.invite_link(secret))
        tls = tls_for(inv)
        pub = Publisher(await redeem(inv, tls, devices=tmp_path / "phone"), tls)
        pub.set_stream(stream_info(hand, build_articulation(hand), 30.0))
        task = asyncio.create_task(pub.run())
        glb = model_glb(hand, HandShape(np.zeros(hand.num_betas)))
        await asyncio.wait_for(pub.publish_blob("model", glb), 30)
        await asyncio.wait_for(pub.publish_blob("recording", moving_hand_recording(hand)), 30)
        pub.stop()
        await task

    asyncio.run(device())
    return pid, vid


def foreground(path: Path) -> np.ndarray:
    """The pixels that are not the scene's background (the hand, a marker), as a mask."""
    rgb = np.asarray(Image.open(path).convert("RGB")).astype(int)
    return np.abs(rgb - BACKGROUND).sum(axis=2) > 40


def near_colour(path: Path, xy, colour, radius: int = 2) -> bool:
    rgb = np.asarray(Image.open(path).convert("RGB")).astype(int)
    x, y = round(xy[0]), round(xy[1])
    patch = rgb[y - radius:y + radius + 1, x - radius:x + radius + 1]
    return bool((np.abs(patch - np.array(colour)).sum(axis=2) < 60).any())


def magenta_at(path: Path, xy, radius: int = 2) -> bool:
    rgb = np.asarray(Image.open(path).convert("RGB")).astype(int)
    x, y = round(xy[0]), round(xy[1])
    patch = rgb[y - radius:y + radius + 1, x - radius:x + radius + 1]
    return bool((patch[..., 2] - patch[..., 1] > 25).any())


def a_finger(mask: np.ndarray, left: int) -> tuple[int, int]:
    """A point well inside a finger (the fingers point down the screen), right of x = left."""
    ys, xs = np.nonzero(mask)
    keep = xs > left
    ys, xs = ys[keep], xs[keep]
    low = np.argsort(ys)[-len(ys) // 8:]  # the lowest eighth of the hand ...
    inner = [(x, y) for x, y in zip(xs[low], ys[low], strict=True)
             if mask[y - 3:y + 4, x - 3:x + 4].all()]  # ... where the skin is all around
    assert inner, "no finger found in the screenshot"
    x, y = inner[len(inner) // 2]
    return int(x), int(y)


def to_the_visits(page) -> None:
    """Signs in as the fixture's clinician and opens stored_visit's patient: its visits listed."""
    page.ask(viewport=list(VIEW))
    page.until("s.server === 'sign in, then open a visit'")
    page.ask(fill={"#signin-user": "moreau", "#signin-password": PASSWORD},
             click="#signin button[type=submit]")
    page.ask(text="#patients", expect="MRN-7")
    page.ask(click="#patients .row")
    page.ask(text="#visits", expect="recording (upload)")


def test_workspace_visit_player_and_annotations(clinic, tmp_path, right_hand, monkeypatch):  # noqa: F811
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "patient-home"))
    shots = Path(os.environ.get("VRMI_SHOTS", tmp_path))
    shots.mkdir(parents=True, exist_ok=True)
    stored_visit(clinic, tmp_path, right_hand)
    page = Page(clinic.base_url + "/")
    try:
        to_the_visits(page)
        page.ask(click="#visits .reinvite")
        page.ask(text="#invitation-code", expect="-", shot=str(shots / "w1-visits.png"))
        black = (np.asarray(Image.open(shots / "w1-visits.png").convert("L")) < 10).sum()
        assert black > 400, "no QR code drawn"  # the page is dark grey; only the code is black

        page.ask(click="#visits .row")  # the page starts afresh on the visit ...
        s = page.until("s.modelLoads === 1 && s.recordingFrames === 60 && s.rendered > 30", 60)
        assert s["source"] == "recording", "an upload opens on its recording, not the live stream"
        s = page.until(f"s.rendered > {s['rendered'] + 10}")  # the status line is written every 10 frames
        assert "PATIENT DISCONNECTED" not in s["status"] and "recording" in s["status"], s["status"]
        s = page.until("s.elapsedUs > 1500000")  # ... and plays it: the hand came close
        x, y, _ = s["handScreen"]
        assert abs(x - VIEW[0] / 2) < 0.1 * VIEW[0] and abs(y - VIEW[1] / 2) < 0.15 * VIEW[1], s["handScreen"]

        # Its motion through the room, as an option: the hand drifts out of the middle.
        s = page.ask(select={"#framing": "space"})["stats"]
        x, y, _ = page.until(f"s.framing === 'space' && s.rendered > {s['rendered'] + 5} "
                             "&& s.elapsedUs > 1500000")["handScreen"]
        assert math.hypot(x - VIEW[0] / 2, y - VIEW[1] / 2) > 0.2 * VIEW[1], (x, y)
        page.ask(select={"#framing": "follow"})
        check_player(page, shots)
        check_annotation(page, shots, clinic)
        # Close: a second click confirms; the visit is closed for good, its room ended.
        page.ask(click="#visits .close")
        page.ask(text="#visits .close", expect="close for good?")
        page.ask(click="#visits .close")
        page.ask(text="#visits .state", expect="closed", shot=str(shots / "w9-closed.png"))
        page.until("s.patient === 'room closed' || s.server !== 'connected'", 20)
        errors = page.errors()
    finally:
        page.close()
    # The sign-in's 401, the stale save's 409, the closed room's 403 (its grants revoked).
    assert only_reported(errors, "status of 401", "status of 409", "status of 403") == []


def check_player(page, shots):
    s = page.ask(press="Space")["stats"]
    assert s["paused"]
    # A known frame, the middle: paused wherever the loop was, the steps below could clamp.
    page.ask(press="Home")
    for _ in range(30):
        s = page.ask(press="ArrowRight")["stats"]
    at = s["playUs"]
    assert at == pytest.approx(30e6 / 30, abs=2)
    s = page.ask(press="ArrowRight")["stats"]
    step = s["playUs"] - at
    frame_us = 1e6 / 30
    assert 0 < step <= 33_400  # onto the next frame, whole
    assert round(s["playUs"] / frame_us) * frame_us == pytest.approx(s["playUs"], abs=2)
    s = page.ask(click="#step-back")["stats"]
    s = page.ask(press="ArrowLeft")["stats"]
    assert s["playUs"] == pytest.approx(at + step - 2 * 1e6 / 30, abs=2)
    assert s["timeText"].endswith(" / 00:02.0") and s["timeText"][:2] == "00", s["timeText"]
    assert page.ask(press="[")["stats"]["speed"] == 0.5
    assert page.ask(press="]")["stats"]["speed"] == 1
    # Loop a selection: two marks, then it plays between them only.
    page.ask(click="#mark")
    for _ in range(20):
        page.ask(press="ArrowLeft")
    s = page.ask(click="#mark")["stats"]
    lo, hi = s["loop"]
    assert hi - lo == pytest.approx(20 * 1e6 / 30, abs=5)
    page.ask(press="Space")
    seen = [page.until(f"s.rendered > {s['rendered'] + 10 * k}")["playUs"] for k in range(1, 8)]
    assert all(lo <= t <= hi for t in seen) and len(set(seen)) > 3, (lo, hi, seen)
    assert page.ask(click="#mark")["stats"]["loop"] is None  # a third mark clears it
    assert page.ask(press="Space")["stats"]["paused"]
    # Mirror: the drawn hand is the unmirrored one turned left-right (the panel folded away;
    # paused, and the view settled on the hand).
    s = page.ask(click="#panel summary")["stats"]
    page.until(f"s.rendered > {s['rendered'] + 40}")
    page.ask(shot=str(shots / "w2-plain.png"))
    page.ask(click="#panel summary")
    page.ask(click="#mirror")
    s = page.ask(click="#panel summary")["stats"]
    page.until(f"s.rendered > {s['rendered'] + 40}")
    s = page.ask(shot=str(shots / "w3-mirrored.png"))["stats"]
    assert s["mirrored"]
    plain, mirrored = (foreground(shots / f"w{n}.png")[60:-60] for n in ("2-plain", "3-mirrored"))
    iou = lambda a, b: (a & b).sum() / max(1, (a | b).sum())  # noqa: E731
    assert plain.sum() > 2000, "no hand drawn"
    flipped, same = iou(mirrored, plain[:, ::-1]), iou(mirrored, plain)
    assert flipped > 0.85 > same + 0.1, (flipped, same)
    page.ask(click="#panel summary")
    page.ask(click="#mirror")
    # The screenshot button: a PNG of the canvas, the hand in it.
    page.ask(download="#screenshot", to=str(shots / "w4-download.png"))
    shot = Image.open(shots / "w4-download.png")
    assert shot.format == "PNG" and shot.size == VIEW
    assert foreground(shots / "w4-download.png").sum() > 2000


def check_annotation(page, shots, server):
    s = page.ask(press="End")["stats"]
    assert s["elapsedUs"] == pytest.approx(59e6 / 30, abs=1)  # the fingers curled most
    page.ask(click="#panel summary")
    page.until(f"s.rendered > {s['rendered'] + 60}")  # the view has followed the hand there
    page.ask(shot=str(shots / "w5-before-pin.png"))
    page.ask(click="#panel summary")
    tip = a_finger(foreground(shots / "w5-before-pin.png")[:-60], left=330)
    page.ask(click="#pin")
    page.ask(clickAt=list(tip))
    page.ask(fill={"#note-body": "redness at the finger's tip"}, click="#note-save")
    s = page.until("s.notes.length === 1 && s.notes[0].id !== undefined && s.notes[0].visible")
    note = s["notes"][0]
    assert math.dist(note["screen"][:2], tip) < 6, (note["screen"], tip)  # pinned where clicked
    assert math.dist(note["screen"][:2], note["skinnedScreen"][:2]) < 0.5
    page.ask(click="#panel summary")
    first = page.ask(shot=str(shots / "w6-pinned.png"))["stats"]["notes"][0]["screen"]
    assert near_colour(shots / "w6-pinned.png", first, MARKER), "the marker is not drawn where the page says"
    page.ask(click="#panel summary")
    at = s["playUs"]

    for _ in range(30):  # 1 s back: the fingers less curled, the marker with them
        page.ask(press="ArrowLeft")
    s = page.ask(click="#panel summary")["stats"]
    page.until(f"s.rendered > {s['rendered'] + 60}")  # the view has followed the hand
    s = page.ask(shot=str(shots / "w7-moved.png"))["stats"]
    later = s["notes"][0]
    page.ask(click="#panel summary")
    assert math.dist(later["screen"][:2], first[:2]) > 8, (later["screen"], first)
    assert math.dist(later["screen"][:2], later["skinnedScreen"][:2]) < 0.5
    # Out of its moment the marker is faint: still magenta over the skin (skin has less blue than green).
    assert later["opacity"] < 1
    assert magenta_at(shots / "w7-moved.png", later["screen"]), "the faint marker is not where the page says"

    # A reload: the visit opens again, the note is listed; "go" takes the player to its time,
    # where the marker is where it was pinned.
    page.ask(reload=True)
    page.until("s.modelLoads === 1 && s.recordingFrames === 60 && s.notes.length === 1 && s.rendered > 30",
               60)
    page.ask(text="#note-list", expect="redness at the finger's tip")
    page.ask(click="#note-list .note button")
    s = page.until(f"s.paused && Math.abs(s.playUs - {at}) < 2 && s.notes[0].visible")
    s = page.until(f"s.rendered > {s['rendered'] + 120}")  # the view has followed the hand there
    again = s["notes"][0]
    assert math.dist(again["screen"][:2], first[:2]) < 1.5, (again["screen"], first)
    stale_edit(page, shots, server, again["id"])
    figures(page, page.until("s.rendered > 0"))


def stale_edit(page, shots, server, note_id: int):
    """Someone else saves the note while this page has it open: the page's save is refused,
    theirs is listed, what was typed stays in the form, and saving again keeps it."""
    page.ask(click="#note-list .note button:nth-of-type(2)")  # edit
    with server.clinic.db.session() as s:
        moreau = s.scalar(sa.select(schema.Clinician).where(schema.Clinician.username == "moreau"))
        visit = annotations.require_annotation(s, moreau, str(note_id))[1]
        (stored,) = annotations.list_annotations(s, server.clinic.sealer, visit, actor="system")
        annotations.edit_annotation(s, server.clinic.sealer, moreau, str(note_id), stored.updated_at,
                                    {"body": "theirs: a small cut"})
    page.ask(fill={"#note-body": "mine: swollen, red"}, click="#note-save")
    page.ask(text="#note-error", expect="changed by someone else")
    page.ask(text="#note-list", expect="theirs: a small cut", shot=str(shots / "w8-stale.png"))
    page.ask(click="#note-save")
    page.ask(text="#note-list", expect="mine: swollen, red")


def figures(page, s):
    """Plays the recording at 1x and samples: the anchor's error and the page's frame time."""
    page.ask(press="Space")
    errors = []
    for _ in range(29):
        s = page.until(f"s.rendered > {s['rendered'] + 2}")
        n = s["notes"][0]
        if n["visible"]:
            errors.append(math.dist(n["screen"][:2], n["skinnedScreen"][:2]))
    assert errors and max(errors) < 1.0, errors
    print(json.dumps({"page_frame_ms_p95": s["scriptMsP95"], "annotation_anchor_error_px": max(errors),
                      "samples": len(errors), "viewport": VIEW}))
