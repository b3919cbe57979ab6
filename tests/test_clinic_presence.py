"""A visit's state moves where it happens (#17): a real patient's device connects (patient
connected), streams (recording), pauses (connected), sends its session (recording, then
ready once it leaves); a crashed server's live state lapses; after a restart a stored visit's
room serves the stream's joints, so the doctor's page can draw its hand; a closed visit's
room says it is closed, for good."""

from __future__ import annotations

import asyncio
import os
import sys
from pathlib import Path

import aiohttp
import pytest
import sqlalchemy as sa

from test_clinic_server import Browser, add_clinician, new_visit, run
from test_streaming_server import STREAM, pose, until
from vrmi.clinic import presence, schema
from vrmi.clinic.schema import AuditEvent, Visit
from vrmi.streaming.invitation import parse_invitation, redeem, tls_for
from vrmi.streaming.publisher import Publisher

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))


@pytest.fixture(autouse=True)
def quick(monkeypatch):
    monkeypatch.setattr(presence, "TICK_S", 0.1)
    monkeypatch.setattr(presence, "FRAMES_IDLE_S", 0.6)


async def shown(b: Browser, patient_id: str, visit_id: str) -> dict:
    status, body = await b.call("GET", f"/api/patients/{patient_id}/visits")
    assert status == 200, body
    (v,) = [v for v in body["visits"] if v["id"] == visit_id]
    return v


async def becomes(b: Browser, patient_id: str, visit_id: str, state: str, timeout_s: float = 10) -> dict:
    """The visit as the clinician's list shows it, once its state is `state`."""
    end = asyncio.get_running_loop().time() + timeout_s
    while True:
        v = await shown(b, patient_id, visit_id)
        if v["state"] == state:
            return v
        assert asyncio.get_running_loop().time() < end, f"still {v['state']}, not {state}"
        await asyncio.sleep(0.05)


async def device(server, v: dict, home) -> Publisher:
    inv = parse_invitation(v["invite"])
    tls = tls_for(inv)
    pub = Publisher(await redeem(inv, tls, devices=home), tls)
    pub.set_stream(STREAM)
    return pub


def state_steps(server, visit_id: str) -> list[tuple[str, str, str]]:
    with server.clinic.db.session() as s:
        rows = s.execute(sa.select(AuditEvent.actor, AuditEvent.detail).where(
            AuditEvent.visit_id == visit_id, AuditEvent.action == "visit_state").order_by(AuditEvent.seq))
        return [(actor, d["from"], d["to"]) for actor, d in rows]


def test_a_visit_moves_through_its_states_as_the_patient_acts(tmp_path, database_url):
    async def body(server, b):
        add_clinician(server, "ada")
        assert await b.sign_in("ada") == 200
        v = await new_visit(b)
        pid, vid = v["visit"]["patient_id"], v["visit"]["id"]
        first = await shown(b, pid, vid)
        assert (first["state"], first["live"], first["jobs"]) == ("waiting", None, [])
        pub = await device(server, v, tmp_path / "phone")
        task = asyncio.create_task(pub.run())
        await asyncio.wait_for(pub.connected.wait(), 10)
        assert (await becomes(b, pid, vid, "connected"))["live"] == "connected"
        for seq in range(15):  # a live take: its frames are being kept
            pub.publish_pose(pose(seq, pub))
            await asyncio.sleep(0.03)
        await becomes(b, pid, vid, "recording")
        await becomes(b, pid, vid, "connected")  # the frames stopped; still there
        await asyncio.wait_for(pub.publish_blob("recording", os.urandom(200_000)), 30)
        with server.clinic.db.session() as s:
            assert s.get_one(Visit, vid).state == "ready"  # stored; the patient is still here
        await becomes(b, pid, vid, "connected")
        pub.stop()
        await task
        v_after = await becomes(b, pid, vid, "ready")
        assert v_after["live"] is None
        steps = state_steps(server, vid)
        assert [(f, t) for _, f, t in steps][:3] == [("waiting", "connected"), ("connected", "recording"),
                                                     ("recording", "connected")]
        assert steps[-1][1:] == ("connected", "ready") and all(a.startswith("device:") for a, *_ in steps)
        # The page's own view of the visit says the same.
        status, visit = await b.call("GET", f"/api/visits/{vid}")
        assert visit["visit"]["state"] == "ready"

    run(tmp_path, database_url, body)


def test_a_stored_visit_serves_its_stream_after_a_restart(tmp_path, database_url):
    async def first(server, b):
        add_clinician(server, "ada")
        assert await b.sign_in("ada") == 200
        v = await new_visit(b)
        pub = await device(server, v, tmp_path / "phone")
        task = asyncio.create_task(pub.run())
        await asyncio.wait_for(pub.publish_blob("recording", os.urandom(50_000)), 30)
        pub.stop()
        await task
        return v["visit"]["id"]

    async def second(server, b, vid):  # a new server on the same data: the room reopens
        assert await b.sign_in("ada") == 200
        with server.clinic.db.session() as s:
            assert s.get_one(Visit, vid).stream == STREAM
        status, watch = await b.call("POST", f"/api/visits/{vid}/watch")
        assert status == 200
        ws = await b.http.ws_connect(f"wss://127.0.0.1:{server.relay.port}/ws/doctor", ssl=b.pin,
                                     protocols=("vrmi.1", f"bearer.{watch['token']}"))
        msg = await until(ws, lambda kind, m: kind == "state")
        assert msg["patient"] == "offline" and msg["stream"] == STREAM and "recording" in msg["blobs"]
        await ws.close()

    run(tmp_path, database_url, first, second)


def test_a_stored_stream_that_fails_the_hellos_checks_is_not_served(tmp_path, database_url):
    async def body(server, b):
        add_clinician(server, "ada")
        assert await b.sign_in("ada") == 200
        v = await new_visit(b)
        vid = v["visit"]["id"]
        with server.clinic.db.session() as s:
            s.get_one(Visit, vid).stream = {**STREAM, "moving": [99]}
        room = server.registry.open_room(vid)
        assert room.stream is None and room.stats["rejected:control"] == 1

    run(tmp_path, database_url, body)


def test_a_closed_visit_tells_its_doctors_it_is_closed(tmp_path, database_url):
    async def body(server, b):
        add_clinician(server, "ada")
        assert await b.sign_in("ada") == 200
        v = await new_visit(b)
        vid, port = v["visit"]["id"], server.relay.port
        status, watch = await b.call("POST", f"/api/visits/{vid}/watch")
        ws = await b.http.ws_connect(f"wss://127.0.0.1:{port}/ws/doctor", ssl=b.pin,
                                     protocols=("vrmi.1", f"bearer.{watch['token']}"))
        await until(ws, lambda kind, m: kind == "state")
        assert (await b.call("POST", f"/api/visits/{vid}/close"))[0] == 200
        msg = await ws.receive()
        while msg.type == aiohttp.WSMsgType.BINARY:
            msg = await ws.receive()
        assert (msg.data, msg.extra) == (4403, "visit closed")
        # What a page asks when its reconnection is refused, with the old token and a new one.
        status, again = await b.call("POST", f"/api/visits/{vid}/watch")
        for token in (watch["token"], again["token"]):
            async with b.http.get(f"{server.base_url}/api/room", ssl=b.pin,
                                  headers={"Authorization": f"Bearer {token}"}) as r:
                assert (r.status, (await r.json())["error"]) == (403, "room closed")
        with server.clinic.db.session() as s:
            assert s.get_one(schema.Visit, vid).state == "closed"

    run(tmp_path, database_url, body)


def test_a_killed_vrmi_serve_restarts_serving_the_stored_visits_hand(tmp_path):
    """The same with a real `vrmi serve` process, killed (SIGKILL) and started again."""
    from clinic_instances import join
    from clinic_proc import Clinician, ClinicProcess, browser
    from clinic_proc import add_clinician as add_user
    from vrmi.clinic.database import Database, default_url

    data = tmp_path / "data"
    add_user(data, "ada")
    server = ClinicProcess(data, tmp_path / "serve.log")

    def stored_stream(visit_id: str):
        db = Database(default_url(data))
        try:
            with db.session() as s:
                return s.get_one(Visit, visit_id).stream
        finally:
            db.dispose()

    async def main():
        async with browser() as http:
            ada = Clinician(http, server)
            await ada.sign_in("ada")
            visit = await ada.new_visit("MRN-R")
            joined = await join(visit["invite"], server, tmp_path / "phone")
            pub = Publisher(joined, tls_for(joined))
            pub.set_stream(STREAM)
            task = asyncio.create_task(pub.run())
            await asyncio.wait_for(pub.publish_blob("recording", os.urandom(80_000)), 30)
            pub.stop()
            await task
            for _ in range(100):  # the stream is kept at the server's next look (a second)
                if await asyncio.to_thread(stored_stream, visit["visit"]) is not None:
                    break
                await asyncio.sleep(0.1)
            server.kill9()
            server.start()
            await ada.sign_in("ada")
            watch = await ada.ok("POST", f"/api/visits/{visit['visit']}/watch")
            ws = await http.ws_connect(server.ws_url("/ws/doctor"), ssl=server.pin(),
                                       protocols=("vrmi.1", f"bearer.{watch['token']}"))
            msg = await until(ws, lambda kind, m: kind == "state")
            await ws.close()
            return msg

    try:
        msg = asyncio.run(main())
    finally:
        server.stop()
    assert msg["patient"] == "offline" and msg["stream"] == STREAM and "recording" in msg["blobs"]
