"""Two `vrmi serve` processes as one clinic (#14, item 10): a real PostgreSQL database, a real
nats-server, one data folder and master key, each server its own port. A clinician's session
made on one works on the other; a patient streaming to A is watched live on B; a recording
uploaded through A is listed and downloaded through B."""

from __future__ import annotations

import asyncio
import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from clinic_instances import Instances, join, measure, on, stream_from, watch  # noqa: E402
from clinic_proc import Clinician, browser  # noqa: E402
from services.nats import NatsServer, find_nats_server  # noqa: E402
from test_streaming_server import STREAM  # noqa: E402
from vrmi.streaming.invitation import tls_for  # noqa: E402
from vrmi.streaming.publisher import Publisher  # noqa: E402


@pytest.fixture
def instances(tmp_path, postgres_cluster):
    binary = find_nats_server()
    if binary is None:
        pytest.skip("nats-server is not installed (Debian's nats-server package)")
    nats = NatsServer(binary)
    try:
        servers = Instances(tmp_path, postgres_cluster.new_database(), nats.url)
        yield servers
        servers.stop()
    finally:
        nats.stop()


def test_session_live_frames_and_recordings_cross_instances(instances, tmp_path):
    a, b = instances.a, instances.b
    assert a.fingerprint == b.fingerprint  # one certificate: either instance behind a balancer
    blob = os.urandom(400_000)

    async def main():
        async with browser() as http:
            on_a = Clinician(http, a)
            await on_a.sign_in("ada")
            on_b = on(on_a, b)
            assert (await on_b.ok("GET", "/api/me"))["clinician"]["username"] == "ada"
            visit = await on_b.new_visit("MRN-X")  # made on B, in the one database
            assert visit["patient"] in {p["id"] for p in (await on_a.ok("GET", "/api/patients"))["patients"]}
            doctor = await watch(on_b, visit["visit"])
            joined = await join(visit["invite"], a, tmp_path / "phone")
            patient = await stream_from(http, joined, a)
            await doctor.wait(lambda d: d.patient() == "live", 20)
            sent = [await patient.send_pose() for _ in range(5)]
            await doctor.wait(lambda d: sent[-1] in d.poses(), 20)  # crossed through NATS
            await patient.ws.close()
            await doctor.close()
            pub = Publisher(joined, tls_for(joined))  # the device's own room token, on A
            pub.set_stream(STREAM)
            task = asyncio.create_task(pub.run())
            await asyncio.wait_for(pub.publish_blob("recording", blob), 30)
            pub.stop()
            await task
            kinds = {r["kind"]: r for r in await on_b.recordings(visit["visit"])}
            assert set(kinds) == {"live", "recording"}  # the live take, kept by A, listed by B
            status, data = await on_b.download(kinds["recording"]["id"])
            assert status == 200 and data == blob  # stored by A, read by B
            assert (await on_a.ok("POST", "/api/signout"))["signed_out"]
            assert (await on_b.call("GET", "/api/me"))[0] == 401  # signed out everywhere

    asyncio.run(asyncio.wait_for(main(), 120))


def test_latency_across_processes(instances, tmp_path):
    figures = asyncio.run(measure(instances.a, instances.b, tmp_path, frames=60))
    assert figures["cross_instance_frames_received"] > 30, figures
    assert 0 < figures["same_instance_latency_ms_median"] < 1000, figures
    assert 0 < figures["cross_instance_latency_ms_median"] < 1000, figures
