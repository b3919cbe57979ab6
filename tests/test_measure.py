"""Clinical measurements (vrmi.measure, vrmi measure): angles of known poses read back,
range/TAM/tremor/tapping on signals with known answers, the command's files and bad input."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa
from mcap.writer import Writer

from vrmi.hand import load_hand_model
from vrmi.hand.articulation import build_articulation
from vrmi.measure import ANGLE_NAMES, angles
from vrmi.measure.motion import active_rom, total_active_motion
from vrmi.measure.normals import tam_grade
from vrmi.measure.tapping import finger_tapping
from vrmi.measure.tremor import tremor
from vrmi.recording import SessionWriter, codec
from vrmi.records import Intrinsics, MeshSessionHeader, PoseFrame, SessionHeader

MODEL = load_hand_model("right")
ART = build_articulation(MODEL)
PALM_TO_CAMERA = np.array([np.pi, 0.0, 0.0])  # the hand's back away from the camera


def params(n: int, **degrees: float) -> np.ndarray:
    """(n, 28) poses at 0.4 m in front of the camera, the named finger DoFs set in degrees
    (articulation signs; names as in ANGLE_NAMES, with the articulation's order)."""
    p = np.zeros((n, 28))
    p[:, 0:3] = PALM_TO_CAMERA
    p[:, 5] = 0.4
    for name, value in degrees.items():
        spec = next(s for s in angles.ANGLES if s.name == name)
        p[:, 6 + spec.dof] = np.radians(value) * spec.sign
    return p


def measured(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    hand = angles.pose_hand(MODEL, MODEL.mean_shape(), ART.quats(p), p[:, 3:6])
    return angles.clinical_angles(ART, hand), angles.view_factors(ART, MODEL, hand)


def test_a_straight_hand_is_zero_and_a_known_flexion_reads_back() -> None:
    straight, _ = measured(params(1))
    assert np.abs(straight).max() < 1e-6
    bent, _ = measured(params(1, index_pip_flexion=40.0, ring_mcp_abduction=10.0,
                              thumb_cmc_opposition=20.0, little_mcp_flexion=-20.0))
    got = dict(zip(ANGLE_NAMES, bent[0]))
    assert got["index_pip_flexion"] == pytest.approx(40.0, abs=0.01)
    assert got["ring_mcp_abduction"] == pytest.approx(10.0, abs=0.01)
    assert got["thumb_cmc_opposition"] == pytest.approx(20.0, abs=0.01)
    assert got["little_mcp_flexion"] == pytest.approx(-20.0, abs=0.01)  # hyperextension
    assert abs(got["middle_pip_flexion"]) < 1e-6


def test_any_pose_within_limits_reads_back_its_angles() -> None:
    rng = np.random.default_rng(3)
    p = params(40)
    p[:, 6:] = rng.uniform(ART.lower[6:], ART.upper[6:], (40, 22))
    got = np.radians(measured(p)[0]) * np.array([s.sign for s in angles.ANGLES])
    want = p[:, 6 + np.array([s.dof for s in angles.ANGLES])]
    assert np.abs(got - want).max() < 1e-6


def test_flexion_seen_from_the_side_is_confident_and_face_on_is_not() -> None:
    k = ANGLE_NAMES.index("index_pip_flexion")
    _, front = measured(params(1, index_pip_flexion=30.0))
    side = params(1, index_pip_flexion=30.0)
    side[:, 0:3] = [0.0, np.pi / 2, 0.0]  # the hand turned a quarter about the camera's y
    _, view = measured(side)
    assert front[0, k] < 0.2 < 0.8 < view[0, k]
    conf = angles.confidences(np.array([0.5]), view, np.zeros_like(view, dtype=bool))
    assert conf[0, k] == pytest.approx(0.5 * view[0, k])
    limits = angles.clinical_limits(ART)
    assert tuple(limits[k]) == pytest.approx((-5, 115))  # the articulation's PIP range
    assert not angles.at_limit(np.full((1, 22), -5.0), limits)[0, k]  # straight rests at -5
    pinned = angles.at_limit(np.full((1, 22), 115.0), limits)
    assert pinned[0, k] and angles.confidences(np.array([0.5]), view, pinned)[0, k] == pytest.approx(
        0.5 * view[0, k] * angles.AT_LIMIT_FACTOR)


def test_rom_takes_confident_frames_and_says_when_it_could_not() -> None:
    t = np.arange(10) / 30
    frames = np.arange(10) + 100
    a = np.array([5, 10, 80, 20, 0, -10, 30, np.nan, 40, 50.0])
    c = np.array([1, 1, 0.1, 1, 1, 1, 1, 0, 1, 1.0])
    r = active_rom(a, c, t, frames)
    assert (r["min_deg"], r["max_deg"], r["arc_deg"]) == (-10, 50, 60)  # the 80 was not seen
    assert (r["min_frame"], r["max_frame"], r["low_confidence"]) == (105, 109, False)
    low = active_rom(a, np.full(10, 0.1), t, frames)
    assert low["max_deg"] == 80 and low["low_confidence"]
    assert active_rom(np.full(10, np.nan), c, t, frames)["status"] == "not enough data"


def test_tam_sums_flexion_less_extension_deficits_and_grades_it() -> None:
    def rom(lo: float, hi: float) -> dict:
        return {"status": "ok", "min_deg": lo, "max_deg": hi, "low_confidence": False}

    tam = total_active_motion([rom(-20, 85), rom(10, 100), rom(5, 70)])
    assert tam["tam_deg"] == 85 + 100 + 70 - 15 and tam["grade"] == "good"  # 240 of 260
    assert [tam_grade(x) for x in (260, 195, 194, 130, 129)] == ["excellent", "good", "fair", "fair", "poor"]
    assert total_active_motion([rom(0, 1), {"status": "not enough data"}])["status"] == "not enough data"


def test_tremor_frequency_and_amplitude_of_a_known_oscillation() -> None:
    rng = np.random.default_rng(1)
    t = np.arange(int(8 * 30)) / 30
    pos = np.stack([0.002 * np.sin(2 * np.pi * 6.2 * t) + 0.03 * t, 0.01 * np.sin(0.5 * t),
                    0.4 + rng.normal(0, 1e-4, len(t))], axis=1)
    pos[50:52] = np.nan  # a short loss is bridged
    r = tremor(t, pos)
    assert r["frequency_hz"] == pytest.approx(6.2, abs=0.15)
    assert r["amplitude_mm"] == pytest.approx(2.0, rel=0.1)
    assert tremor(t[:90], pos[:90])["status"] == "not measurable"  # 3 s
    assert "frame rate" in tremor(t[::2], pos[::2])["reason"]  # 15 Hz


def test_tapping_counts_taps_rate_amplitude_and_decrement() -> None:
    t = np.arange(int(5 * 30)) / 30
    phase = 2 * np.pi * 2.0 * t  # 2 taps a second
    amp = np.interp(t, [0, 5], [0.06, 0.03])  # the opening halves over the taps
    d = 0.01 + amp * 0.5 * (1 - np.cos(phase))
    r = finger_tapping(t, d)
    # Closings at 0.5, 1.0, ... 4.5 s (the one at 0 s is the recording's edge): 8 taps between.
    assert r["taps"] == 8 and r["rate_hz"] == pytest.approx(2.0, rel=0.02)
    # The openings at 0.75 s and 4.25 s: 55.5 and 34.5 mm.
    assert r["amplitude_mm_per_tap"][0] == pytest.approx(55.5, abs=1.0)
    assert r["amplitude_decrement"]["change_first_to_last"] == pytest.approx(34.5 / 55.5 - 1, abs=0.02)
    assert r["rate_decrement"]["change_first_to_last"] == pytest.approx(0, abs=0.02)
    assert finger_tapping(t[:20], d[:20])["status"] == "not enough data"


def write_session(path: Path, side: str = "right", n: int = 150) -> None:
    """A fitted-looking session: the index flexing and relaxing twice, the hand seen from the side."""
    model = load_hand_model(side)
    art = build_articulation(model)
    p = params(n)
    p[:, 0:3] = [0.0, np.pi / 2, 0.0]
    p[:, 6 + 8] = np.radians(45) * (1 - np.cos(2 * np.pi * np.arange(n) / 75))
    quats = art.quats(p)
    header = SessionHeader("anny", side, np.zeros(model.num_betas), 1.0, "model-average",
                           model.joint_names, model.parents,
                           Intrinsics(500, 500, 320, 240, 640, 480, "default-fov"), 30.0)
    with SessionWriter(path, header) as w:
        for i in range(n):
            ok = i != 20
            w.write_pose(PoseFrame(i, i / 30, ok, 0.95 if ok else 0.0, quats[i] if ok else None,
                                   p[i, 3:6] if ok else None))


def test_no_joint_with_a_range_in_both_sessions_is_not_compared(tmp_path: Path) -> None:
    from vrmi.pipeline.measure import compare, measure_session

    write_session(tmp_path / "now.mcap")
    write_session(tmp_path / "short.mcap", n=2)  # two frames: no range anywhere
    c = compare(measure_session(tmp_path / "now.mcap"), measure_session(tmp_path / "short.mcap"))
    assert c["status"] == "not compared" and "no joint has a range in both" in c["reason"]


def vrmi(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vrmi.cli", "measure", *map(str, args)],
                          capture_output=True, text=True)


def test_vrmi_measure_writes_three_files_and_compares(tmp_path: Path) -> None:
    write_session(tmp_path / "now.mcap")
    write_session(tmp_path / "left.mcap", side="left")
    out = tmp_path / "out"
    r = vrmi(tmp_path / "now.mcap", "-o", out, "--compare", tmp_path / "left.mcap")
    assert r.returncode == 0, r.stderr
    assert "not compared" in r.stdout and "left hand" in r.stdout
    doc = json.loads((out / "measures.json").read_text())
    pip = doc["rom"]["index_pip_flexion"]
    assert pip["max_deg"] == pytest.approx(90, abs=0.5) and pip["min_deg"] == pytest.approx(0, abs=0.5)
    assert doc["tam"]["middle"]["tam_deg"] == pytest.approx(0, abs=0.5)
    assert any("default intrinsics" in c for c in doc["caveats"])
    assert doc["dimensions"]["relative"] and doc["comparison"]["status"] == "not compared"
    rows = (out / "angles.csv").read_text().splitlines()
    assert len(rows) == 151 and rows[21].split(",")[3] == ""  # frame 20 lost
    assert (out / "report.pdf").read_bytes().startswith(b"%PDF")
    again = vrmi(tmp_path / "now.mcap", "-o", tmp_path / "same", "--compare", tmp_path / "now.mcap")
    same = json.loads((tmp_path / "same" / "measures.json").read_text())["comparison"]
    assert same["status"] == "ok" and same["rom"]["index_pip_flexion"]["arc_deg_change_deg"] == 0
    assert again.returncode == 0


def test_bad_sessions_end_in_one_line_and_leave_nothing(tmp_path: Path) -> None:
    mesh = tmp_path / "mesh.mcap"
    with SessionWriter(mesh, MeshSessionHeader(Intrinsics(500, 500, 320, 240, 640, 480), 30.0)):
        pass
    corrupt = tmp_path / "corrupt.mcap"
    corrupt.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 64)
    newer = tmp_path / "newer.mcap"
    message = {"format": "vrmi.session/2", "kind": "hand"}
    with open(newer, "wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema("vrmi.SessionHeader", "jsonschema",
                                   json.dumps(codec.HEADER_SCHEMA).encode())
        w.add_message(w.register_channel("/vrmi/header", "json", schema), log_time=0,
                      data=json.dumps(message).encode(), publish_time=0)
        w.finish()
    for path, why in ((mesh, "mesh-only"), (corrupt, "not a vrmi session"), (newer, "vrmi.session/2")):
        out = tmp_path / f"out-{path.stem}"
        r = vrmi(path, "-o", out)
        assert r.returncode == 2 and why in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
        assert not out.exists()


def test_measures_are_kept_with_the_visit_audited_and_trended(database, tmp_path: Path) -> None:
    import secrets

    from vrmi.clinic import audit, visits
    from vrmi.clinic.access import Refusal
    from vrmi.clinic.measurements import measure_trend, store_measures
    from vrmi.clinic.schema import AuditEvent, Clinician
    from vrmi.clinic.vault import Sealer
    from vrmi.pipeline.measure import run_measure

    write_session(tmp_path / "s.mcap")
    doc = run_measure(tmp_path / "s.mcap", tmp_path / "out")
    with database.session() as s:
        doctor = Clinician(username=f"d-{secrets.token_hex(4)}", display_name="d", password_hash="-")
        s.add(doctor)
        s.flush()
        p = visits.create_patient(s, Sealer(secrets.token_bytes(32)), doctor, reference="MRN-1")
        v = visits.create_visit(s, doctor, p.id, protocol="rom")
        r = visits.add_recording(s, v, "recording", "upload", "k1", "0" * 64, 10, actor="system")
        rows = store_measures(s, v, r.id, doc, "system")
        assert len(rows) == 22 + 5 + 5 + 4
        with pytest.raises(Refusal, match="no such recording"):
            store_measures(s, v, "nope", doc, "system")
        trend = measure_trend(s, p.id, "rom:index_pip_flexion")
        assert len(trend) == 1 and trend[0][2]["max_deg"] == pytest.approx(90, abs=0.5)
        events = s.scalars(sa.select(AuditEvent).where(AuditEvent.action == "store_measures")).all()
        assert [e.detail["measures"] for e in events] == [36]
        assert audit.verify(s).broken_at is None


def test_the_angles_channel_round_trips_and_vrmi_measure_reads_it(tmp_path: Path) -> None:
    """A 1.2 session keeps each frame's angles (/vrmi/angles); measure reads them, and an old
    session without them is measured the same, from its poses."""
    from vrmi.pipeline.measure import measure_session
    from vrmi.recording import SessionError, open_session

    old = tmp_path / "old.mcap"
    write_session(old)
    s = open_session(old)
    assert s.angles is None
    frames = angles.angle_frames(MODEL, ART, MODEL.mean_shape(), s.frames)
    assert frames[20].degrees is None and not frames[20].confidence.any()  # the lost frame
    frames[40] = dataclasses.replace(frames[40], degrees=frames[40].degrees + 7.0)  # marks the stored
    new = tmp_path / "new.mcap"
    with SessionWriter(new, s.hand_header()) as w:
        for f, a in zip(s.frames, frames):
            w.write_pose(f)
            w.write_angles(a)
    back = open_session(new).angles
    assert back is not None and back.names == ANGLE_NAMES and back.stored.all()
    want = np.array([a.degrees if a.degrees is not None else np.full(22, np.nan) for a in frames])
    assert np.allclose(back.degrees, want, equal_nan=True)
    assert np.allclose(back.confidence, [a.confidence for a in frames])
    before, after = measure_session(old), measure_session(new)
    assert (before.angles_source, after.angles_source) == ("computed", "session")
    assert np.allclose(after.measured.angles[40], before.measured.angles[40] + 7.0)
    keep = np.arange(len(frames)) != 40
    assert np.allclose(after.measured.angles[keep], before.measured.angles[keep], atol=1e-9, equal_nan=True)
    assert np.allclose(after.measured.confidence, before.measured.confidence)
    # Angles of a frame with no pose: damaged, said so.
    bad = tmp_path / "bad.mcap"
    with SessionWriter(bad, s.hand_header()) as w:
        w.write_pose(s.frame(0))
        w.write_angles(dataclasses.replace(frames[1], index=99))
    with pytest.raises(SessionError, match="angles of frame 99, which has no pose"):
        open_session(bad)
    with SessionWriter(tmp_path / "x.mcap", s.hand_header()) as w, \
            pytest.raises(SessionError, match="indices must increase"):
        w.write_angles(frames[3])
        w.write_angles(frames[2])


def wire_angles(stream: dict, frames: list[bytes]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """The angles of wire pose frames ({seq: (degrees, confidence)}), the same function over the
    rotations as the wire carries them (the stream's moving joints; the others at rest)."""
    from vrmi.streaming import wire

    model = load_hand_model(stream["side"])
    poses = [wire.decode_pose(f) for f in frames]
    quats = np.tile([0.0, 0.0, 0.0, 1.0], (len(poses), model.num_joints, 1))
    for i, p in enumerate(poses):
        quats[i, stream["moving"]] = p.quats if p.tracked else np.nan
    trans = np.array([p.translation if p.tracked else np.full(3, np.nan) for p in poses])
    a = angles.hand_angles(model, build_articulation(model), model.mean_shape(), quats, trans,
                           np.array([p.confidence for p in poses]))
    return {p.seq: (a.degrees[i], a.confidence[i]) for i, p in enumerate(poses)}


def test_the_clinics_live_fit_keeps_each_poses_angles_in_the_take(tmp_path: Path, database_url: str,
                                                                   monkeypatch) -> None:
    """A browser's landmarks fitted by the server: the visit's live take holds, after each pose
    it fitted, that pose's angles, as vrmi.measure computes them from the pose."""
    import asyncio

    from test_clinic_live import live_recordings
    from test_clinic_live_fit import landmark_frames
    from test_clinic_server import add_clinician, new_visit, run
    from vrmi.clinic import live
    from vrmi.streaming.invitation import parse_invitation, redeem, tls_for
    from vrmi.streaming.landmarks import encode_landmarks

    monkeypatch.setattr(live, "FLUSH_S", 0.2)

    async def body(server, b) -> dict:
        import aiohttp

        add_clinician(server, "ada")
        assert await b.sign_in("ada") == 200
        v = await new_visit(b)
        inv = parse_invitation(v["invite"])
        joined = await redeem(inv, tls_for(inv), devices=tmp_path / "phone")
        async with aiohttp.ClientSession() as phone:
            patient = await phone.ws_connect(f"wss://127.0.0.1:{server.relay.port}/ws/patient", ssl=b.pin,
                                             protocols=("vrmi.1",),
                                             headers={"Authorization": f"Bearer {joined.token}"})
            # Until the server has fitted enough of them (a slow machine drops frames, newest
            # wins), 20 s at most.
            for m in landmark_frames(600):
                if len(server.fits.step_ms) >= 15:
                    break
                await patient.send_bytes(encode_landmarks(m))
                await asyncio.sleep(1 / 30)
            for _ in range(100):
                if not server.fits.busy:
                    break
                await asyncio.sleep(0.1)
            await patient.close()
        found = []
        for _ in range(4):
            found = found or await live_recordings(b, v["visit"]["id"])
        (rec,) = found
        status, data = await b.call("GET", f"/api/recordings/{rec['id']}")
        assert status == 200
        header, frames = live.read_live(data)
        stored = live.read_live_angles(data)
        assert header["format"] == live.FORMAT and len(stored) >= 8
        want = wire_angles(header["stream"], [f for _, f in frames])
        tracked = [a for _, a in stored if a.degrees is not None]
        assert tracked and all(a.names == ANGLE_NAMES for _, a in stored)
        for a in tracked:  # the wire's rotations are within 0.23 degrees of the fit's
            deg, conf = want[a.index]
            assert np.abs(a.degrees - deg).max() < 1.0 and np.abs(a.confidence - conf).max() < 0.05
        return {}

    run(tmp_path, database_url, body)


def test_tremor_is_read_from_the_detections_whatever_smoothed_the_fit() -> None:
    """A 6 Hz, 2 mm tremor that the fit's smoothing took most of: the detector's keypoints
    (a session's keypoints2d) still hold it all, and tremor is read from them."""
    from vrmi.measure import Detected, measure_recording

    n = 180
    t = np.arange(n) / 30
    shake = 0.002 * np.sin(2 * np.pi * 6 * t)
    true, smoothed = params(n), params(n)
    true[:, 3] += shake
    smoothed[:, 3] += 0.25 * shake  # a filter that kept a quarter of it
    shape = MODEL.mean_shape()
    kp = angles.pose_hand(MODEL, shape, ART.quats(true), true[:, 3:6]).keypoints
    fx = fy = 600.0
    seen = np.stack([kp[..., 0] / kp[..., 2] * fx + 320, kp[..., 1] / kp[..., 2] * fy + 240], axis=-1)
    args = (MODEL, shape, "user-hand-length", "file", ART.quats(smoothed), smoothed[:, 3:6], np.ones(n), t,
            np.arange(n))
    got = measure_recording(*args, detected=Detected(seen, fx, fy)).measures["tremor"]["index"]
    fitted = measure_recording(*args).measures["tremor"]["index"]
    assert got["source"] == "detections" and got["amplitude_mm"] == pytest.approx(2.0, rel=0.05)
    assert fitted["source"] == "fitted hand" and fitted["amplitude_mm"] == pytest.approx(0.5, rel=0.1)
    seen[30, 8] = np.nan  # a tracked frame not seen (filled by the fit): bridged, as a loss is
    cut = measure_recording(*args, detected=Detected(seen, fx, fy)).measures["tremor"]["index"]
    assert cut["source"] == "detections"
    assert cut["amplitude_mm"] == pytest.approx(2.0, rel=0.05)
    seen[:, 8] = np.nan  # none at all: the fitted hand's, said so
    assert measure_recording(*args, detected=Detected(seen, fx, fy)).measures["tremor"]["index"]["source"] \
        == "fitted hand"
