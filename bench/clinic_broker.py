"""Live frames across server instances: a pose frame from the patient to a doctor on another
instance (through a real nats-server) against one on the same instance, in the same run.

    .venv/bin/python bench/clinic_broker.py [--frames 200] [--fps 30] [-o out/bench/broker.json]

Two relays (streaming.server.RelayServer) in this process on loopback, each with its own
Registry, Fanout and NATS connection, hold one room id; the patient (raw WSS) is on A, one
doctor on A and one on B. Latency: a doctor's arrival time minus the frame's capture time,
one clock. Everything shares one event loop (the patient, both relays, both doctors), as
on a loaded machine; the figures are for comparing the two paths, not absolute.
Cluster, Doctor and Patient are also what tests/test_clinic_broker.py drives.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import aiohttp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "tests"))

from services.nats import NatsServer, find_nats_server  # noqa: E402
from vrmi.clinic.broker import Broker, NatsBroker  # noqa: E402
from vrmi.clinic.fanout import HEARTBEAT_S, Fanout  # noqa: E402
from vrmi.streaming import wire  # noqa: E402
from vrmi.streaming.registry import Registry  # noqa: E402
from vrmi.streaming.server import RelayServer  # noqa: E402
from vrmi.streaming.tls import ensure_self_signed  # noqa: E402

STREAM = {"hand_model": "anny", "side": "right", "joint_names": [f"j{i}" for i in range(21)],
          "moving": list(range(16)), "fps": 30.0}


def now_us() -> int:
    return time.time_ns() // 1000


@dataclass
class Instance:
    server: RelayServer
    fanout: Fanout
    broker: Broker
    tokens: dict[str, str] = field(default_factory=dict)  # scope -> token for the room


class Doctor:
    """A doctor's socket on one instance; every message kept with its arrival time (us)."""

    def __init__(self, ws: aiohttp.ClientWebSocketResponse) -> None:
        self.ws = ws
        self.messages: list[tuple[int, bytes]] = []
        self._arrived = asyncio.Event()
        self._reader = asyncio.create_task(self._read())

    async def _read(self) -> None:
        async for msg in self.ws:
            if msg.type == aiohttp.WSMsgType.BINARY:
                self.messages.append((now_us(), msg.data))
                self._arrived.set()

    def poses(self) -> list[bytes]:
        return [m for _, m in self.messages if wire.message_type(m) == wire.POSE]

    def controls(self, kind: str) -> list[dict[str, Any]]:
        decoded = (wire.decode_control(m) for _, m in self.messages
                   if wire.message_type(m) == wire.CONTROL)
        return [c for c in decoded if c["kind"] == kind]

    def patient(self) -> str | None:
        """The patient's state in the latest state message (live, offline, waiting)."""
        states = self.controls("state")
        return states[-1]["patient"] if states else None

    async def wait(self, until: Callable[[Doctor], bool], timeout_s: float = 10.0) -> None:
        async with asyncio.timeout(timeout_s):
            while not until(self):
                self._arrived.clear()
                await self._arrived.wait()

    async def close(self) -> None:
        await self.ws.close()
        await self._reader


class Patient:
    """A patient's raw WSS uplink that has said its hello."""

    def __init__(self, ws: aiohttp.ClientWebSocketResponse) -> None:
        self.ws, self.seq = ws, 0

    async def send_pose(self) -> bytes:
        """The next pose frame, captured now -> its bytes as sent."""
        quats = np.tile([0.0, 0.0, 0.0, 1.0], (len(STREAM["moving"]), 1))
        frame = wire.encode_pose(wire.WirePose(self.seq, now_us(), True, 0.9,
                                               np.array([self.seq / 1e3, 0.0, 0.4]), quats))
        self.seq += 1
        await self.ws.send_bytes(frame)
        return frame

    async def stream(self, frames: int, fps: float) -> list[bytes]:
        sent = []
        for _ in range(frames):
            sent.append(await self.send_pose())
            await asyncio.sleep(1 / fps)
        return sent


class Cluster:
    """Relay instances in this process sharing one room id, one broker connection each."""

    def __init__(self, tls: tuple[Path, Path], brokers: Sequence[Broker],
                 heartbeat_s: float = HEARTBEAT_S) -> None:
        self.tls, self.brokers, self.heartbeat_s = tls, brokers, heartbeat_s
        self.instances: list[Instance] = []
        self.room_id = "room-" + str(time.time_ns())

    async def __aenter__(self) -> Cluster:
        self.http = aiohttp.ClientSession()
        for broker in self.brokers:
            await self.add(broker)
        return self

    async def add(self, broker: Broker) -> Instance:
        """One more relay (its own Registry) with the cluster's room opened on it."""
        server = RelayServer(*self.tls, port=0, registry=Registry())
        await server.start()
        fanout = Fanout(broker, self.heartbeat_s)
        await fanout.start()
        room, doctor, patient, _ = server.registry.create_room(room_id=self.room_id)
        await fanout.open(room)
        self.instances.append(Instance(server, fanout, broker,
                                       {"doctor": doctor, "patient": patient}))
        return self.instances[-1]

    async def __aexit__(self, *exc: object) -> None:
        await self.http.close()
        for instance in self.instances:
            await instance.fanout.stop()
            await instance.server.stop()
            await instance.broker.close()

    def _url(self, i: int, path: str) -> tuple[str, aiohttp.Fingerprint]:
        server = self.instances[i].server
        return (f"wss://127.0.0.1:{server.port}{path}",
                aiohttp.Fingerprint(bytes.fromhex(server.fingerprint)))

    async def doctor(self, i: int) -> Doctor:
        url, pin = self._url(i, "/ws/doctor")
        token = self.instances[i].tokens["doctor"]
        return Doctor(await self.http.ws_connect(url, ssl=pin, protocols=("vrmi.1", f"bearer.{token}")))

    async def patient(self, i: int) -> Patient:
        url, pin = self._url(i, "/ws/patient")
        token = self.instances[i].tokens["patient"]
        ws = await self.http.ws_connect(url, ssl=pin, headers={"Authorization": f"Bearer {token}"})
        await ws.send_bytes(wire.encode_control({"kind": "hello", "stream": STREAM}))
        return Patient(ws)


async def watched(cluster: Cluster) -> tuple[Doctor, Doctor, Patient]:
    """A doctor on A, one on B, then the patient on A, once B shows its stream live."""
    same, cross = await cluster.doctor(0), await cluster.doctor(1)
    patient = await cluster.patient(0)
    await cross.wait(lambda d: d.patient() == "live" and d.controls("state")[-1]["stream"] == STREAM)
    return same, cross, patient


def _latencies_ms(doctor: Doctor) -> list[float]:
    return [(at - wire.decode_pose(m).capture_us) / 1e3 for at, m in doctor.messages
            if wire.message_type(m) == wire.POSE]


async def measure(nats_url: str, tls: tuple[Path, Path], frames: int = 200,
                  fps: float = 30.0) -> dict[str, Any]:
    """Patient on A, doctors on A and B, `frames` pose frames at `fps` -> the figures."""
    brokers = [await NatsBroker.connect(nats_url) for _ in range(2)]
    async with Cluster(tls, brokers) as cluster:
        same, cross, patient = await watched(cluster)
        sent = await patient.stream(frames, fps)
        for doctor in (same, cross):
            await doctor.wait(lambda d: sent[-1] in d.poses())
        await patient.ws.close()
        figures = {}
        for name, doctor, instance in (("same", same, cluster.instances[0]),
                                       ("cross", cross, cluster.instances[1])):
            ms = sorted(_latencies_ms(doctor))
            # A frame not received was replaced in the doctor's outbox (latest wins), if not lost.
            (viewer,) = instance.server.registry.rooms[cluster.room_id].viewers
            figures[f"{name}_instance_frames_replaced"] = viewer.replaced
            figures[f"{name}_instance_latency_ms_median"] = round(statistics.median(ms), 3)
            figures[f"{name}_instance_latency_ms_p95"] = round(ms[int(0.95 * (len(ms) - 1))], 3)
            figures[f"{name}_instance_frames_received"] = len(ms)
            await doctor.close()
    return {**figures, "frames_sent": frames, "fps": fps,
            "dropped": sum(b.dropped for b in brokers)}


def latency_main(description: str, measure_for: Callable[[int, float], dict[str, Any]]) -> None:
    """The command line both latency benches share: --frames, --fps, -o; prints the figures."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--fps", type=float, default=30.0)
    parser.add_argument("-o", "--output", type=Path)
    args = parser.parse_args()
    text = json.dumps(measure_for(args.frames, args.fps), indent=2)
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(text + "\n")
    print(text)


def measure_in_process(frames: int, fps: float) -> dict[str, Any]:
    """Both relays in this process, against a nats-server of their own."""
    binary = find_nats_server()
    if binary is None:
        sys.exit("nats-server is not installed (Debian's nats-server package)")
    nats = NatsServer(binary)
    try:
        with tempfile.TemporaryDirectory() as folder:
            return asyncio.run(measure(nats.url, ensure_self_signed(Path(folder)), frames, fps))
    finally:
        nats.stop()


if __name__ == "__main__":
    latency_main(__doc__.split("\n\n")[0], measure_in_process)
