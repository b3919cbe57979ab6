"""Two `vrmi serve` processes as one clinic: one PostgreSQL database, one nats-server, one
data folder (objects, uploads, the TLS certificate), one master key file; each its own port,
as behind a load balancer. The latency of a pose frame from a patient on A to a doctor on
B, against one on A, in the same run and the same processes.

    .venv/bin/python bench/clinic_instances.py [--frames 200] [--fps 30] [-o out/bench/instances.json]

The patient (raw WSS) and both doctors are this process, so one clock times capture and
arrival; the servers are processes of their own (bench/clinic_broker.py times the same paths
with the relays in one process). tests/test_clinic_instances.py drives the same helpers.
"""

from __future__ import annotations

import asyncio
import secrets
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

import aiohttp

from clinic_broker import STREAM, Doctor, Patient, latency_main
from clinic_proc import Clinician, ClinicProcess, add_clinician, browser
from soak import rehost
from vrmi.streaming import wire
from vrmi.streaming.invitation import Invitation, parse_invitation, redeem, tls_for


class Instances:
    """Servers A and B (started in turn: the first start of a data folder makes its TLS
    certificate and key check) and a clinician account, "ada"."""

    def __init__(self, work: Path, database: str, broker: str) -> None:
        self.key = work / "master.key"
        self.key.write_text(secrets.token_hex(32) + "\n")
        self.key.chmod(0o600)
        data = work / "data"
        add_clinician(data, "ada", database=database)
        self.a = ClinicProcess(data, work / "a.log", database=database, broker=broker,
                               master_key_file=self.key)
        try:
            self.b = ClinicProcess(data, work / "b.log", database=database, broker=broker,
                                   master_key_file=self.key)
        except BaseException:
            self.a.stop()
            raise

    def stop(self) -> None:
        self.a.stop()
        self.b.stop()


def on(clinician: Clinician, server: ClinicProcess) -> Clinician:
    """The same browser session, talking to another instance."""
    other = Clinician(clinician.http, server)
    other.csrf = clinician.csrf
    return other


async def watch(clinician: Clinician, visit_id: str) -> Doctor:
    """The visit's live room watched on the clinician's instance."""
    token = (await clinician.ok("POST", f"/api/visits/{visit_id}/watch"))["token"]
    at = clinician.at
    ws = await clinician.http.ws_connect(at.ws_url("/ws/doctor"), ssl=at.pin(),
                                         protocols=("vrmi.1", f"bearer.{token}"))
    return Doctor(ws)


async def join(invite: str, server: ClinicProcess, devices: Path) -> Invitation:
    """The patient's device redeems the invitation at server -> the invitation with its room token."""
    inv = parse_invitation(rehost(invite, server.base.split("://", 1)[1]))
    return await redeem(inv, tls_for(inv), devices=devices)


async def stream_from(http: aiohttp.ClientSession, joined: Invitation, server: ClinicProcess) -> Patient:
    """The patient's raw WSS uplink to server, its hello said."""
    ws = await http.ws_connect(server.ws_url("/ws/patient"), ssl=server.pin(),
                               headers={"Authorization": f"Bearer {joined.token}"})
    await ws.send_bytes(wire.encode_control({"kind": "hello", "stream": STREAM}))
    return Patient(ws)


def latencies_ms(doctor: Doctor) -> list[float]:
    return [(at - wire.decode_pose(m).capture_us) / 1e3 for at, m in doctor.messages
            if wire.message_type(m) == wire.POSE]


async def measure(a: ClinicProcess, b: ClinicProcess, work: Path, frames: int = 200,
                  fps: float = 30.0) -> dict[str, Any]:
    """A visit made on B, the patient streaming to A, a doctor watching on A and one on B."""
    async with browser() as http:
        ada = Clinician(http, b)
        await ada.sign_in("ada")
        visit = await ada.new_visit("LATENCY")
        same, cross = await watch(on(ada, a), visit["visit"]), await watch(ada, visit["visit"])
        patient = await stream_from(http, await join(visit["invite"], a, work / "devices"), a)
        await cross.wait(lambda d: d.patient() == "live", 20)
        sent = await patient.stream(frames, fps)
        for doctor in (same, cross):
            await doctor.wait(lambda d: sent[-1] in d.poses(), 20)
        await patient.ws.close()
        figures: dict[str, Any] = {}
        for name, doctor in (("same", same), ("cross", cross)):
            ms = sorted(latencies_ms(doctor))
            figures[f"{name}_instance_latency_ms_median"] = round(statistics.median(ms), 3)
            figures[f"{name}_instance_latency_ms_p95"] = round(ms[int(0.95 * (len(ms) - 1))], 3)
            figures[f"{name}_instance_frames_received"] = len(ms)
            await doctor.close()
    return {**figures, "frames_sent": frames, "fps": fps}


def measure_processes(frames: int = 200, fps: float = 30.0) -> dict[str, Any]:
    """A real PostgreSQL cluster and nats-server (tests/services), two server processes, the figures."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from services.nats import NatsServer, find_nats_server
    from services.postgres import Cluster

    binary = find_nats_server()
    if binary is None:
        raise RuntimeError("nats-server is not installed (Debian's nats-server package)")
    nats, cluster = NatsServer(binary), Cluster()
    try:
        with tempfile.TemporaryDirectory() as folder:
            servers = Instances(Path(folder), cluster.new_database(), nats.url)
            try:
                return asyncio.run(measure(servers.a, servers.b, Path(folder), frames, fps))
            finally:
                servers.stop()
    finally:
        cluster.stop()
        nats.stop()


if __name__ == "__main__":
    latency_main(__doc__.split("\n\n")[0], measure_processes)
