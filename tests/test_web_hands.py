"""A session with both hands (docs/session.md 1.3) as `vrmi upload` sends it and the doctor's
page shows it: prepare_upload's second_model and second_recording (of the first hand's
recording, docs/protocol.md); in headless Chromium on the clinic's server, the patient's
device (the real Publisher) sending them, the page drawing the second hand where it was beside
the first (both hands' translations are in the one camera's space), posed from its own frames
on the first's clock; a one-hand recording sent after it
takes the second hand away (its frames are of the other recording)."""

from __future__ import annotations

import dataclasses
import hashlib
import os
from pathlib import Path

import numpy as np
import pytest

from test_hardening_page import only_reported
from test_web_clinic import PASSWORD, clinic  # noqa: F401 (fixture)
from test_web_compare import curl_of, curling_frames, signed_in, upload
from test_web_doctor import pytestmark  # noqa: F401 (skip mark)
from test_web_workspace import VIEW
from vrmi.capture import default_intrinsics
from vrmi.clinic import schema, visits
from vrmi.hand.articulation import build_articulation
from vrmi.pipeline.upload import prepare_upload, recording_blob
from vrmi.recording import SessionWriter
from vrmi.records import PoseFrame, SessionHeader
from vrmi.streaming import wire

FRAMES = 60
CURL = 1.2
APART = 0.15


def _header(hand, side: str) -> SessionHeader:
    return SessionHeader(hand_model="anny", side=side, betas=np.zeros(hand.num_betas), scale=1.0,
                         scale_source="model-average", joint_names=hand.joint_names,
                         parents=hand.parents, intrinsics=default_intrinsics(640, 480), source_fps=30.0)


def _frames(hand, curl: float) -> list[PoseFrame]:
    """FRAMES frames at 30 Hz, the fingers curling evenly from straight to curl."""
    return curling_frames(hand, FRAMES, curl)


def two_hand_session(path: Path, right_hand, left_hand) -> Path:
    """A right hand kept open, a left one curling APART m to its right (camera x), in one session."""
    with SessionWriter(path, _header(right_hand, "right"), second=_header(left_hand, "left")) as w:
        for a, b in zip(_frames(right_hand, 0.0), _frames(left_hand, CURL)):
            w.write_pose(a)
            w.write_pose(dataclasses.replace(b, translation=b.translation + [APART, 0, 0]), hand=1)
    return path


def test_the_upload_of_a_two_hand_session_holds_the_second_hand(tmp_path, right_hand, left_hand):
    up = prepare_upload(two_hand_session(tmp_path / "two.mcap", right_hand, left_hand))
    assert up.second_hand == "left"
    second = up.blobs["second_recording"]
    assert second[:32] == hashlib.sha256(up.blobs["recording"]).digest()
    # The second hand's frames as the recording's are laid out: same size, its own curl.
    frames = second[32:]
    assert len(frames) == len(up.blobs["recording"])
    size = len(frames) // FRAMES
    last = wire.decode_pose(frames[-size:])
    assert last.capture_us == round(1e6 * (FRAMES - 1) / 30) and last.tracked
    assert up.blobs["second_model"][:4] == b"glTF"
    for name in up.blobs:
        wire.split_blob(name, up.blobs[name])  # each a blob the wire carries
    with SessionWriter(tmp_path / "one.mcap", _header(right_hand, "right")) as w:
        for f in _frames(right_hand, 0.0):
            w.write_pose(f)
    one = prepare_upload(tmp_path / "one.mcap")
    assert one.second_hand is None and set(one.blobs) == {"model", "recording", "keyframes"}
    with pytest.raises(wire.WireError, match="second_recording: .* at most"):
        wire.pack_second_recording(b"", bytes(wire.MAX_BLOB))
    # A job's blobs are kept as the visit's recordings of their kind: every one the wire carries.
    assert set(wire.BLOB_KINDS) <= set(schema.RECORDING_KINDS)


def test_the_doctor_sees_both_hands(clinic, tmp_path, right_hand, left_hand, monkeypatch):  # noqa: F811
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "patient-home"))
    shots = Path(os.environ.get("VRMI_SHOTS", tmp_path))
    shots.mkdir(parents=True, exist_ok=True)
    with clinic.clinic.db.session() as s:
        moreau = s.query(schema.Clinician).filter_by(username="moreau").one()
        pid = visits.create_patient(s, clinic.clinic.sealer, moreau, reference="MRN-2", name="Ada L").id
    up = prepare_upload(two_hand_session(tmp_path / "two.mcap", right_hand, left_hand))
    vid = upload(clinic, tmp_path, pid, "both hands", right_hand, up.blobs)
    # Another visit whose newest recording is a one-hand one: the second hand there is of another.
    one = recording_blob(_frames(right_hand, 0.0)[:40], build_articulation(right_hand).moving_joints)
    stale = upload(clinic, tmp_path, pid, "stale second hand", right_hand, {**up.blobs, "recording": one})
    page = signed_in(clinic, vid, "MRN-2")
    try:
        s = page.until("s.recordingFrames === 60 && s.compare !== null && s.compare.secondHand"
                       " && s.rendered > 30", 60)
        assert s["compare"]["side"] == "left" and s["compare"]["frames"] == FRAMES
        page.until("s.elapsedUs > 1e6")  # the second hand's fingers half curled or more
        page.ask(press="Space")  # paused: a still picture
        page.ask(click="#panel summary")
        s = page.until(f"s.rendered > {s['rendered'] + 60}")
        s = page.ask(shot=str(shots / "h1-both-hands.png"))["stats"]
        (xa, ya, _), (xb, yb, _) = s["handScreen"], s["compare"]["handScreen"]
        # Where the camera saw it: APART to the right of the first, at its height (the pair
        # framed together about the middle of the canvas beside the panel).
        assert xa < xb and abs(ya - yb) < 0.05 * VIEW[1], (xa, ya, xb, yb)
        assert xa < VIEW[0] / 2 < xb and s["compare"]["sync"] == "same", (xa, xb)
        # The second hand's pose is its own frames' at the first hand's time.
        t = s["elapsedUs"] / 1e6
        assert abs(curl_of(s["compare"]["boneQuats"][1]) - CURL * min(1.0, t * 30 / (FRAMES - 1))) < 0.05, t
        errors = page.errors()
    finally:
        page.close()
    assert only_reported(errors, "status of 401") == []
    page = signed_in(clinic, stale, "MRN-2")
    try:
        s = page.until("s.recordingFrames === 40 && s.modelLoads === 1 && s.secondHandLoaded.model"
                       " && s.secondHandLoaded.frames === 60", 60)
        s = page.until(f"s.rendered > {s['rendered'] + 30}")
        assert s["compare"] is None, s["compare"]
        errors = page.errors()
    finally:
        page.close()
    assert only_reported(errors, "status of 401") == []
