"""Live frames and notices across server instances (#14, item 10): relays on real sockets in
this process, each with its own Registry and NATS connection, through a real nats-server."""

from __future__ import annotations

import asyncio
import socket
import sys
import time
from pathlib import Path

import aiohttp
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from clinic_broker import STREAM, Cluster, measure, watched  # noqa: E402
from services.nats import NatsServer, find_nats_server  # noqa: E402
from vrmi.clinic.broker import LocalBroker, NatsBroker, subject  # noqa: E402
from vrmi.errors import VrmiError  # noqa: E402
from vrmi.streaming import wire  # noqa: E402
from vrmi.streaming.outbox import Viewer  # noqa: E402
from vrmi.streaming.rooms import Room  # noqa: E402
from vrmi.streaming.tls import ensure_self_signed  # noqa: E402


@pytest.fixture(scope="module")
def tls(tmp_path_factory):
    return ensure_self_signed(tmp_path_factory.mktemp("tls"))


@pytest.fixture
def nats_server():
    binary = find_nats_server()
    if binary is None:
        pytest.skip("nats-server is not installed (Debian's nats-server package)")
    server = NatsServer(binary)
    yield server
    server.stop()


def run(body, timeout_s=60):
    asyncio.run(asyncio.wait_for(body(), timeout_s))


async def brokers(url, n=2):
    return [await NatsBroker.connect(url) for _ in range(n)]


async def until(condition, timeout_s=15.0):
    end = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < end, "timed out"
        await asyncio.sleep(0.05)


def the_viewer(instance, room_id) -> Viewer:
    (viewer,) = instance.server.registry.rooms[room_id].viewers
    return viewer


def test_a_doctor_on_another_instance_gets_the_state_and_every_frame(tls, nats_server):
    async def body():
        async with Cluster(tls, await brokers(nats_server.url)) as c:
            here, there, patient = await watched(c)
            assert there.controls("state")[0]["patient"] == "waiting"
            sent = await patient.stream(60, 60.0)
            for i, doctor in enumerate((here, there)):
                await doctor.wait(lambda d: sent[-1] in d.poses())
                got = doctor.poses()
                # Byte-identical and in order; a frame missing only where the doctor's
                # outbox replaced it (latest wins), none lost on the way.
                assert got == [f for f in sent if f in got]
                assert len(sent) - len(got) == the_viewer(c.instances[i], c.room_id).replaced
            assert c.instances[0].fanout.stats["dropped"] == 0
            assert c.instances[1].server.registry.rooms[c.room_id].stats["poses_in"] == 0
            # A doctor joining on B gets the state and the latest pose at once.
            late = await c.doctor(1)
            await late.wait(lambda d: len(d.poses()) == 1)
            assert late.patient() == "live" and late.poses() == [sent[-1]]
            assert wire.decode_control(late.messages[0][1])["kind"] == "state"
            # An instance that opens the room now asks for it, and is told.
            third = await c.add((await brokers(nats_server.url, 1))[0])
            fresh = await c.doctor(2)
            await fresh.wait(lambda d: d.patient() == "live" and d.poses() == [sent[-1]])
            assert third.fanout.stats["in:latest"] == 1
            await patient.ws.close()
            for doctor in (here, there, fresh):
                await doctor.wait(lambda d: d.patient() == "offline")
            assert there.controls("state")[-1]["stream"] == STREAM
    run(body)


def test_frames_flow_again_after_the_broker_restarts(tls, nats_server):
    async def body():
        nats = await brokers(nats_server.url)
        async with Cluster(tls, nats) as c:
            here, there, patient = await watched(c)
            first = await patient.send_pose()
            await there.wait(lambda d: first in d.poses())
            nats_server.kill()
            await until(lambda: not any(b.connected for b in nats))
            # The relay does not wait for the broker: the doctor here gets it, B does not.
            lost = await patient.send_pose()
            await here.wait(lambda d: lost in d.poses())
            assert nats[0].dropped >= 1 and lost not in there.poses()
            nats_server.start()
            await until(lambda: all(b.connected for b in nats))

            async def flowing():
                while True:  # the first may go before B has subscribed again
                    frame = await patient.send_pose()
                    try:
                        return await there.wait(lambda d, frame=frame: frame in d.poses(), 0.5)
                    except TimeoutError:
                        pass

            await asyncio.wait_for(flowing(), 15)
            assert there.patient() == "live"
    run(body)


def test_with_the_local_broker_nothing_crosses(tls):
    async def body():
        async with Cluster(tls, [LocalBroker(), LocalBroker()]) as c:
            here, there = await c.doctor(0), await c.doctor(1)
            patient = await c.patient(0)
            sent = await patient.stream(10, 60.0)
            await here.wait(lambda d: sent[-1] in d.poses())
            await asyncio.sleep(0.3)
            assert here.patient() == "live"
            assert there.poses() == [] and there.patient() == "waiting"
    run(body)


def test_an_instance_gone_silent_shows_its_patient_offline(tls, nats_server):
    async def body():
        async with Cluster(tls, await brokers(nats_server.url), heartbeat_s=0.2) as c:
            _, there, patient = await watched(c)
            await asyncio.sleep(1.0)  # five beats: the heartbeat keeps it live
            assert there.patient() == "live"
            await c.instances[0].fanout.stop()  # A says no more, as if it had crashed
            await there.wait(lambda d: d.patient() == "offline", 3)
            assert there.controls("state")[-1]["stream"] == STREAM
            assert not patient.ws.closed  # A's own state says live all along
    run(body)


def test_closing_the_room_on_one_instance_ends_its_subscription_there_only(tls, nats_server):
    async def body():
        nats = await brokers(nats_server.url)
        async with Cluster(tls, nats) as c:
            here, there, patient = await watched(c)
            b = c.instances[1]
            r = await c.http.delete(f"https://127.0.0.1:{b.server.port}/api/room",
                                    ssl=aiohttp.Fingerprint(bytes.fromhex(b.server.fingerprint)),
                                    headers={"Authorization": f"Bearer {b.tokens['doctor']}"})
            assert r.status == 200
            await there.wait(lambda d: bool(d.controls("closed")))
            assert c.room_id not in b.fanout.rooms
            await asyncio.sleep(0.3)  # the unsubscription reaches the broker
            received = nats[1].received
            sent = await patient.stream(5, 60.0)
            await here.wait(lambda d: sent[-1] in d.poses())
            await asyncio.sleep(0.3)
            assert nats[1].received == received  # B is no longer sent the room's frames
            assert not here.controls("closed")  # and A's doctors are not told it closed
    run(body)


class Told:
    """An observer that keeps what the room tells it."""

    def __init__(self) -> None:
        self.told: list[tuple[str, bytes]] = []

    def pose(self, room_id, frame):
        self.told.append(("pose", frame))

    def state(self, room_id, message):
        self.told.append(("state", message))

    def notice(self, room_id, message, in_state):
        self.told.append(("notice" + "_in_state" * in_state, message))


async def drain(viewer: Viewer) -> list[bytes]:
    out = []
    while viewer.pending:
        out.append(await viewer.next())
    return out


def test_the_room_seam_tells_its_observer_and_never_echoes_remote_traffic():
    async def body():
        room, told = Room("r1"), Told()
        room.observers.append(told)
        elsewhere = wire.encode_control({"kind": "state", "patient": "live", "stream": STREAM,
                                         "blobs": {}})
        frame = wire.encode_pose(wire.WirePose(7, 1, False, 0.0, np.zeros(3), np.zeros((0, 4))))
        notice = wire.encode_control({"kind": "blob", "blob": "model", "sha256": "00", "size": 1})
        room.remote_state(elsewhere)
        room.remote_pose(frame)
        room.remote_notice(notice, True)
        assert told.told == []  # nothing from elsewhere goes back out
        assert await drain(room.join()) == [elsewhere, frame]
        conn = object()
        room.attach_patient(conn)  # the patient here now: its own state wins
        assert told.told == [("state", room.state_message())] and room.shown_state() != elsewhere
        room.remote_pose(b"ignored")
        assert room.latest_pose == frame
        room.on_patient_message(wire.encode_control({"kind": "hello", "stream": STREAM}))
        mine = wire.encode_pose(wire.WirePose(0, 1, True, 1.0, np.zeros(3),
                                              np.tile([0.0, 0.0, 0.0, 1.0], (16, 1))))
        room.on_patient_message(mine)
        room.broadcast(notice, in_state=True)
        assert [k for k, _ in told.told] == ["state", "state", "pose", "notice_in_state"]
        assert told.told[2][1] == mine
        room.detach_patient(conn)  # gone from here: the state from elsewhere shows again
        assert wire.decode_control(told.told[-1][1])["patient"] == "offline"
        assert room.shown_state() == elsewhere
    run(body)


def test_bad_room_ids_and_an_unreachable_broker_are_named():
    with pytest.raises(VrmiError, match="room id 'a.b'"):
        subject("a.b", "pose")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nothing listens there once closed
    with pytest.raises(VrmiError, match=rf"nats://127.0.0.1:{port} cannot be reached") as e:
        asyncio.run(NatsBroker.connect(f"nats://vrmi:hunter2@127.0.0.1:{port}", timeout_s=1.0))
    assert "hunter2" not in str(e.value)


def test_the_latency_figures(tls, nats_server):
    figures = asyncio.run(measure(nats_server.url, tls, frames=30, fps=30.0))
    assert figures["cross_instance_frames_received"] >= 25 and figures["dropped"] == 0
    assert 0 < figures["same_instance_latency_ms_median"] < 100
    assert 0 < figures["cross_instance_latency_ms_median"] < 100


def test_a_job_ended_on_one_instance_reaches_the_room_on_another(tmp_path, nats_server):
    """A job's page blobs stored by instance A: the visit's room open on instance B (a real
    ClinicServer on the same NATS) loads them from the clinic's records when A tells it, so a
    doctor watching through B sees the processed recording without reopening the room."""
    import sqlalchemy as sa

    from test_clinic_server import add_clinician
    from vrmi.clinic import schema, visits
    from vrmi.clinic.fanout import Fanout
    from vrmi.clinic.objects import new_key
    from vrmi.clinic.server import ClinicConfig, ClinicServer

    blobs = {"recording": b"poses " * 1000, "model": b"glTF" + bytes(5000)}
    stream = STREAM

    async def body():
        server = ClinicServer(ClinicConfig(data=tmp_path / "b", port=0, quic=False,
                                           broker=nats_server.url))
        await server.start()
        (a,) = await brokers(nats_server.url, 1)
        instance_a = Fanout(a)
        await instance_a.start()
        try:
            add_clinician(server, "ada")
            with server.clinic.db.session() as s:
                ada = s.scalar(sa.select(schema.Clinician))
                p = visits.create_patient(s, server.clinic.sealer, ada, reference="MRN-9")
                visit_id = visits.create_visit(s, ada, p.id).id
            room = server.registry.open_room(visit_id)  # a doctor watches through B
            await server.fanout.open(room)
            with server.clinic.db.session() as s:  # then A's job stores its results
                v = s.get_one(schema.Visit, visit_id)
                v.stream = stream
                for kind, data in blobs.items():
                    key = new_key()
                    info = server.clinic.objects.put(key, data)
                    visits.add_recording(s, v, kind, "job", key, info.sha256, info.size,
                                         actor="system")
            assert room.blobs == {}
            instance_a.job_done(visit_id)
            await until(lambda: set(room.blobs) == set(blobs))
            assert {k: b.data for k, b in room.blobs.items()} == blobs
            assert room.stream == stream
        finally:
            await instance_a.stop()
            await a.close()
            await server.stop()
    run(body)
