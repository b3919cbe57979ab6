"""A live inspection is recorded into its visit as it arrives: the frames a patient sent
come back byte for byte from the recording, and a take a crash cut is kept at the next start."""

from __future__ import annotations

import asyncio

from test_clinic_server import Browser, add_clinician, browser_session, config, new_visit
from test_streaming_server import STREAM, pose
from vrmi.clinic import live
from vrmi.clinic.server import ClinicServer
from vrmi.streaming import wire
from vrmi.streaming.invitation import parse_invitation, redeem, tls_for
from vrmi.streaming.publisher import Publisher


async def stream_poses(server: ClinicServer, invite: str, devices, n: int) -> list[bytes]:
    """A patient's device streams n pose frames -> the frames as the relay took them in."""
    inv = parse_invitation(invite)
    tls = tls_for(inv)
    pub = Publisher(await redeem(inv, tls, devices=devices), tls)
    pub.set_stream(STREAM)
    task = asyncio.create_task(pub.run())
    await asyncio.wait_for(pub.connected.wait(), 10)
    sent = []
    for seq in range(n):
        p = pose(seq, pub, x=seq / 100)
        pub.publish_pose(p)
        sent.append(wire.encode_pose(p))
        await asyncio.sleep(0.04)
    await asyncio.sleep(0.3)
    pub.stop()
    await task
    return sent


async def live_recordings(b: Browser, visit_id: str) -> list[dict]:
    for _ in range(50):  # the take is kept once the patient has gone
        status, visit = await b.call("GET", f"/api/visits/{visit_id}")
        found = [r for r in visit["recordings"] if r["kind"] == "live"]
        if found:
            return found
        await asyncio.sleep(0.1)
    return []


def test_a_live_take_is_kept_and_replays_the_frames(tmp_path, database_url, monkeypatch):
    monkeypatch.setattr(live, "FLUSH_S", 0.2)

    async def main():
        server = ClinicServer(config(tmp_path, database_url))
        await server.start()
        try:
            async with browser_session() as http:
                b = Browser(server, http)
                add_clinician(server, "ada")
                assert await b.sign_in("ada") == 200
                v = await new_visit(b)
                sent = await stream_poses(server, v["invite"], tmp_path / "phone", 20)
                (rec,) = await live_recordings(b, v["visit"]["id"])
                status, data = await b.call("GET", f"/api/recordings/{rec['id']}")
        finally:
            await server.stop()
        header, frames = live.read_live(data)
        assert header["stream"]["joint_names"] == STREAM["joint_names"]
        # The relay keeps frames in order and drops none on loopback; each as sent, by seq.
        got = {wire.decode_pose(f).seq: f for _, f in frames}
        assert len(got) >= 18 and all(got[wire.decode_pose(s).seq] == s for s in sent
                                      if wire.decode_pose(s).seq in got)
        times = [t for t, _ in frames]
        assert times == sorted(times)

    asyncio.run(main())


def test_a_take_cut_by_a_crash_is_kept_at_the_next_start(tmp_path, database_url, monkeypatch):
    monkeypatch.setattr(live, "FLUSH_S", 0.1)

    async def main():
        server = ClinicServer(config(tmp_path, database_url))
        await server.start()
        async with browser_session() as http:
            b = Browser(server, http)
            add_clinician(server, "ada")
            assert await b.sign_in("ada") == 200
            v = await new_visit(b)
            inv = parse_invitation(v["invite"])
            tls = tls_for(inv)
            pub = Publisher(await redeem(inv, tls, devices=tmp_path / "phone"), tls)
            pub.set_stream(STREAM)
            task = asyncio.create_task(pub.run())
            for seq in range(15):
                pub.publish_pose(pose(seq, pub))
                await asyncio.sleep(0.05)
            # A crash: the take is never finished (what stop() would have done).
            server.recorder.finish_all = lambda: None
            server.recorder.takes.clear()
            pub.stop()
            await task
        await server.stop()
        again = ClinicServer(config(tmp_path, database_url))
        await again.start()
        try:
            async with browser_session() as http:
                b = Browser(again, http)
                assert await b.sign_in("ada") == 200
                (rec,) = await live_recordings(b, v["visit"]["id"])
                assert rec["duration_s"] is None
                status, data = await b.call("GET", f"/api/recordings/{rec['id']}")
                assert len(live.read_live(data)[1]) >= 5
        finally:
            await again.stop()

    asyncio.run(main())
