"""The doctor's page measures the hand (#16): web/angles.js, a port of vrmi.measure.angles, gives
the angles Python stores in a session for the same frames (as the page gets them: the
recording blob `vrmi upload` sends), and the page's readouts, plot and range extremes follow
the playback: readouts change with time, low confidence is shown as such, a click on an
extreme jumps to its frame. Screenshots: VRMI_SHOTS=dir."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from test_web_clinic import clinic  # noqa: F401 (fixture)
from test_web_doctor import server  # noqa: F401 (fixture)
from vrmi.hand import HandShape, load_hand_model
from vrmi.hand.articulation import build_articulation
from vrmi.measure import ANGLE_NAMES
from vrmi.measure.angles import angle_frames
from vrmi.measure.page_table import page_module
from vrmi.pipeline.upload import recording_blob
from vrmi.records import PoseFrame

WEB = Path(__file__).resolve().parents[1] / "src" / "vrmi" / "web"
needs_node = pytest.mark.skipif(shutil.which("node") is None, reason="needs node")


def random_frames(side: str, n: int, seed: int) -> tuple[list[PoseFrame], HandShape]:
    """n poses within the joint limits, each hand turned its own way 0.3-0.6 m from the camera,
    every 7th frame lost; a shape other than the mean (the page uses the mean's rest joints)."""
    model = load_hand_model(side)
    art = build_articulation(model)
    rng = np.random.default_rng(seed)
    p = np.zeros((n, 28))
    p[:, 6:] = rng.uniform(art.lower[6:], art.upper[6:], (n, 22))
    p[:, 0:3] = rng.normal(0, 1.2, (n, 3))
    p[:, 3:6] = np.column_stack([rng.uniform(-0.1, 0.1, (n, 2)), rng.uniform(0.3, 0.6, n)])
    quats = art.quats(p)
    frames = [PoseFrame(i, i / 30, i % 7 != 3, float(rng.uniform(0.5, 1)) if i % 7 != 3 else 0.0,
                        quats[i] if i % 7 != 3 else None, p[i, 3:6] if i % 7 != 3 else None)
              for i in range(n)]
    return frames, model.with_length(HandShape(rng.normal(0, 1, model.num_betas)), 0.172)


def page_angles(side: str, blob: bytes, rest: np.ndarray) -> list[dict]:
    """The page's angles of every frame of a recording blob (node runs web/angles.js), for a
    hand whose rest joints are rest (J, 3) (the page reads them off the model GLB)."""
    moving = build_articulation(load_hand_model(side)).moving_joints.tolist()
    script = f"""
      import {{ readFileSync }} from 'node:fs';
      import {{ decodeRecording }} from '{(WEB / "wire.js").as_uri()}';
      import {{ frameAngles, tableFor }} from '{(WEB / "angles.js").as_uri()}';
      import {{ ANNY }} from '{(WEB / "angle_table.js").as_uri()}';
      const data = readFileSync(0);
      const table = tableFor({{hand_model: 'anny', side: '{side}', joint_names: ANNY['{side}'].joint_names}});
      const frames = decodeRecording(data.buffer.slice(data.byteOffset, data.byteOffset + data.length));
      const moving = {json.dumps(moving)}, rest = {json.dumps(rest.tolist())};
      console.log(JSON.stringify(frames.map((f) => frameAngles(table, moving, f, rest))));
    """
    out = subprocess.run(["node", "--input-type=module", "-e", script], input=blob, capture_output=True,
                         check=True)
    return json.loads(out.stdout)


def test_the_pages_angle_table_is_pythons() -> None:
    assert (WEB / "angle_table.js").read_text() == page_module(), \
        "regenerate it: python -m vrmi.measure.page_table > src/vrmi/web/angle_table.js"


@needs_node
@pytest.mark.parametrize("side", ["right", "left"])
def test_the_pages_angles_are_pythons_on_the_same_frames(side: str) -> None:
    frames, shape = random_frames(side, 120, seed=3 if side == "right" else 4)
    model = load_hand_model(side)
    art = build_articulation(model)
    python = angle_frames(model, art, shape, frames)  # what vrmi process stores
    page = page_angles(side, recording_blob(frames, art.moving_joints), model.rest(shape).joints)
    assert len(page) == len(python)
    deg_err, conf_err = [], []
    for a, js in zip(python, page, strict=True):
        assert (a.degrees is None) == (js["degrees"] is None)
        conf_err.append(np.abs(a.confidence - js["confidence"]).max())
        if a.degrees is not None:
            deg_err.append(np.abs(a.degrees - js["degrees"]).max())
    # The wire's rotations are within 0.23 degrees of the fit's, its score within 1/255 and
    # its translation within 0.05 mm.
    print(f"page vs Python angles ({side}): max {max(deg_err):.3f} deg, confidence max {max(conf_err):.4f}")
    assert max(deg_err) < 1.0 and np.median(deg_err) < 0.4
    assert max(conf_err) < 0.01
    assert len(ANGLE_NAMES) == len(page[0]["confidence"])


N = 90  # 3 s at 30 Hz
VIEW = (1100, 900)


def demo_session(path: Path):
    """A session as vrmi process writes it (poses and their angles): the index finger bends to
    80 degrees and back seen from the side (confident), then, the palm turned to the camera,
    bends to 40 (its flexion all in depth: low confidence); frame 20 lost."""
    from vrmi.recording import SessionWriter, open_session
    from vrmi.records import Intrinsics, SessionHeader

    model = load_hand_model("right")
    art = build_articulation(model)
    shape = model.with_length(HandShape(np.random.default_rng(5).normal(0, 1, model.num_betas)), 0.18)
    u = np.arange(N) / N
    p = np.zeros((N, 28))
    side, front = np.array([0.0, np.pi / 2, 0.0]), np.array([np.pi, 0.0, 0.0])
    p[:, 0:3] = np.where((u < 0.5)[:, None], side, front)
    p[:, 5] = 0.45
    bend = np.where(u < 0.5, 80 * np.sin(np.pi * u / 0.5), 40 * np.sin(np.pi * (u - 0.5) / 0.5))
    p[:, 6 + 8] = np.radians(bend)  # index PIP
    p[:, 6 + 6] = np.radians(bend / 2)  # index MCP
    quats = art.quats(p)
    frames = [PoseFrame(i, i / 30, i != 20, 0.95 if i != 20 else 0.0, quats[i] if i != 20 else None,
                        p[i, 3:6] if i != 20 else None) for i in range(N)]
    header = SessionHeader("anny", "right", shape.betas, shape.scale, "user-hand-length", model.joint_names,
                           model.parents, Intrinsics(600, 600, 320, 240, 640, 480, "file"), 30.0)
    with SessionWriter(path, header) as w:
        for f, a in zip(frames, angle_frames(model, art, shape, frames), strict=True):
            w.write_pose(f)
            w.write_angles(a)
    return open_session(path), model, shape


def upload(clinic_server, tmp_path: Path, session, model, shape) -> None:
    """The fixture clinician's patient and visit, and the patient's device uploading the
    session's hand model and its recording, as vrmi upload sends them."""
    import asyncio

    import sqlalchemy as sa

    from vrmi.clinic import invitations, schema, visits
    from vrmi.pipeline.handmodel import model_glb, stream_info
    from vrmi.streaming.invitation import parse_invitation, redeem, tls_for
    from vrmi.streaming.publisher import Publisher

    with clinic_server.clinic.db.session() as s:
        moreau = s.scalar(sa.select(schema.Clinician).where(schema.Clinician.username == "moreau"))
        p = visits.create_patient(s, clinic_server.clinic.sealer, moreau, reference="MRN-7", name="Ada L")
        v = visits.create_visit(s, moreau, p.id)
        secret, _ = invitations.issue_invitation(s, v, 3600, actor="system")
    art = build_articulation(model)

    async def device():
        inv = parse_invitation(clinic_server.invite_link(secret))
        tls = tls_for(inv)
        pub = Publisher(await redeem(inv, tls, devices=tmp_path / "phone"), tls)
        pub.set_stream(stream_info(model, art, 30.0))
        task = asyncio.create_task(pub.run())
        await asyncio.wait_for(pub.publish_blob("model", model_glb(model, shape)), 30)
        blob = recording_blob(session.frames, art.moving_joints)
        await asyncio.wait_for(pub.publish_blob("recording", blob), 30)
        pub.stop()
        await task

    asyncio.run(device())


def readout(page, angle: str, expect: str = "") -> str:
    """The angle's readout, once the page has drawn two more frames (it writes it per frame)."""
    rendered = page.ask()["stats"]["rendered"]
    page.until(f"s.rendered > {rendered + 2}")
    return page.ask(text=f"#measure-readouts .readout[data-angle={angle}] .value", expect=expect)["text"]


def degrees_of(text: str) -> float:
    return float(text.split("°")[0])


def test_the_doctors_page_reads_out_plots_and_jumps_to_the_extremes(clinic, tmp_path, monkeypatch):  # noqa: F811
    from test_hardening_page import Page, only_reported
    from test_web_workspace import to_the_visits
    from vrmi.measure.motion import active_rom

    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "patient-home"))
    shots = Path(os.environ.get("VRMI_SHOTS", tmp_path))
    shots.mkdir(parents=True, exist_ok=True)
    session, model, shape = demo_session(tmp_path / "demo.mcap")
    stored = session.angles
    pip = ANGLE_NAMES.index("index_pip_flexion")
    assert stored is not None and stored.confidence[10, pip] > 0.6 > 0.3 > stored.confidence[75, pip]
    rom = active_rom(stored.degrees[:, pip], stored.confidence[:, pip], session.times, np.arange(N))
    upload(clinic, tmp_path, session, model, shape)
    page = Page(clinic.base_url + "/")
    try:
        to_the_visits(page)
        page.ask(viewport=list(VIEW))
        page.ask(click="#visits .row")
        page.until(f"s.modelLoads === 1 && s.recordingFrames === {N} && s.rendered > 30", 60)
        page.ask(press="Space")
        page.ask(press="Home")
        # The index PIP is picked at first; at the first frame the finger is straight.
        start = page.until("s.paused && s.elapsedUs === 0")
        assert abs(degrees_of(readout(page, "index_pip_flexion"))) < 1.0, readout(page, "index_pip_flexion")
        for _ in range(10):
            s = page.ask(press="ArrowRight")["stats"]
        assert s["elapsedUs"] == pytest.approx(10e6 / 30, abs=2) and s["playUs"] > start["playUs"]
        ten = readout(page, "index_pip_flexion")  # it changed with the time, to Python's value there
        assert degrees_of(ten) == pytest.approx(stored.degrees[10, pip], abs=0.5) and "low" not in ten
        # Another joint's readout beside it.
        page.ask(select={"#measure-joint": str(ANGLE_NAMES.index("index_mcp_flexion"))})
        mcp = ANGLE_NAMES.index("index_mcp_flexion")
        got = degrees_of(readout(page, "index_mcp_flexion"))
        assert got == pytest.approx(stored.degrees[10, mcp], abs=0.5)
        page.ask(select={"#measure-joint": str(pip)})
        # The extremes: the mark on the plot takes the player to the frame of the maximum.
        s = page.ask(click="#measure-mark-max")["stats"]
        assert s["paused"] and s["elapsedUs"] == pytest.approx(rom["max_frame"] * 1e6 / 30, abs=2)
        assert degrees_of(readout(page, "index_pip_flexion")) == pytest.approx(rom["max_deg"], abs=0.5)
        assert f"max {rom['max_deg']:.1f}°" in page.ask(text="#measure-max")["text"]
        s = page.ask(click="#measure-min")["stats"]
        assert s["elapsedUs"] == pytest.approx(rom["min_frame"] * 1e6 / 30, abs=2)
        page.ask(shot=str(shots / "m1-extreme.png"))
        # Palm to the camera, the flexion is in depth: its value is shown as low confidence.
        for _ in range(75 - rom["min_frame"]):
            s = page.ask(press="ArrowRight")["stats"]
        assert s["elapsedUs"] == pytest.approx(75e6 / 30, abs=2)
        low = readout(page, "index_pip_flexion", expect="low confidence")
        assert page.ask(text="#measure-readouts .readout.low[data-angle=index_pip_flexion]")["text"]
        assert degrees_of(low) == pytest.approx(stored.degrees[75, pip], abs=0.5)
        page.ask(shot=str(shots / "m2-low-confidence.png"))
        # The lost frame says so.
        for _ in range(75 - 20):
            page.ask(press="ArrowLeft")
        assert readout(page, "index_pip_flexion") == "hand lost"
        errors = page.errors()
    finally:
        page.close()
    assert only_reported(errors, "status of 401") == []


def test_the_live_streams_angles_are_read_out_as_they_come(server, right_hand, tmp_path):  # noqa: F811
    """Live: the readout follows the stream's poses, and a click on the live plot's maximum
    stops on that frame, the readout its value."""
    from test_hardening_page import Page, Patient, only_reported
    from test_web_doctor import create_room
    from vrmi.pipeline.handmodel import model_glb, stream_info

    shots = Path(os.environ.get("VRMI_SHOTS", tmp_path))
    shots.mkdir(parents=True, exist_ok=True)
    stream = stream_info(right_hand, build_articulation(right_hand), 30.0)
    room = create_room(server)
    patient = Patient(room, stream)
    page = Page(room["doctor_link"])
    try:
        patient.blob("model", model_glb(right_hand, HandShape(np.zeros(right_hand.num_betas))))
        patient.start_poses()
        page.until("s.modelLoads > 0 && s.received > 30 && s.lastDisplayed !== null")
        page.ask(viewport=list(VIEW), click="#panel summary")  # the relay's page opens with its panel folded
        seen = {readout(page, "index_pip_flexion") for _ in range(6)}
        assert len(seen) >= 3, seen  # it moves with the hand
        page.ask(shot=str(shots / "m3-live.png"))
        most = page.ask(text="#measure-max", expect="max ")["text"]
        s = page.ask(click="#measure-max")["stats"]  # (its mark on the plot slides with the window)
        assert s["paused"] and s["source"] == "live"
        value = float(page.ask(text="#measure-max")["text"].split()[1].rstrip("°"))
        assert degrees_of(readout(page, "index_pip_flexion")) == pytest.approx(value, abs=0.5), most
        errors = page.errors()
    finally:
        page.close()
        patient.stop()
    assert only_reported(errors) == []
