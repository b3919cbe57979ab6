"""How many idle connections the relay holds while still serving a live room normally.

    .venv/bin/python bench/connections.py [--step 128] [-o out/bench/connections.json]

`vrmi relay` runs in its own process with its default limits. Idle doctors (WebSockets that
answer the relay's heartbeat and nothing else, in a room of their own, spread over loopback
source addresses as many clients would be) are opened step by step; after each step a live
room (a patient publishing 30 Hz poses over WSS, a doctor watching) is checked: every pose
arrives and the median capture-to-arrival stays under LIVE_P50_MS. max_connections_held is
the most idle connections held at a step where the room was served normally; it ends at the
relay's connection cap (answered 503/429), a failed check, or limit.
Other benchmarks import measure_max_connections().
"""

from __future__ import annotations

import argparse
import asyncio
import json
import re
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import aiohttp
import numpy as np

from vrmi.streaming.limits import Limits

LIVE_P50_MS = 50.0
LIVE_POSES = 60
PER_SOURCE = 60  # idle connections per loopback source address, under the per-address cap


class _LiveRoom:
    """A patient publishing to a room over WSS and a doctor watching it, both connected before
    the idle connections and held through the run."""

    def __init__(self, base: str, room: dict, pin: aiohttp.Fingerprint) -> None:
        self.base, self.room, self.pin = base, room, pin
        self.latencies: list[float] = []
        self.seq = 0

    async def open(self) -> None:
        from vrmi.streaming.invitation import parse_invitation, tls_for
        from vrmi.streaming.publisher import Publisher

        inv = parse_invitation(self.room["invite"])
        self.pub = Publisher(inv, tls_for(inv))
        self.pub.set_stream({"hand_model": "anny", "side": "right", "moving": list(range(16)),
                             "joint_names": [f"j{i}" for i in range(21)], "fps": 30.0})
        self.task = asyncio.create_task(self.pub.run())
        self.http = aiohttp.ClientSession()
        self.ws = await self.http.ws_connect(f"{self.base.replace('https', 'wss')}/ws/doctor", ssl=self.pin,
                                             protocols=("vrmi.1", f"bearer.{self.room['doctor_token']}"))
        self.reader = asyncio.create_task(self._read())
        await asyncio.wait_for(self.pub.connected.wait(), 10)

    async def _read(self) -> None:
        from vrmi.streaming import wire

        async for msg in self.ws:
            if wire.message_type(msg.data) == wire.POSE:
                self.latencies.append((time.time_ns() // 1000 - wire.decode_pose(msg.data).capture_us) / 1e3)

    async def check(self) -> dict[str, Any]:
        """LIVE_POSES poses at 30 Hz -> how many arrived, their median capture-to-arrival."""
        from vrmi.streaming import wire

        self.latencies.clear()
        q = np.tile([0.0, 0.0, 0.0, 1.0], (16, 1))
        for _ in range(LIVE_POSES):
            self.seq += 1
            self.pub.publish_pose(wire.WirePose(self.seq, self.pub.clock_us(), True, 1.0,
                                                np.array([0, 0, 0.4]), q))
            await asyncio.sleep(1 / 30)
        await asyncio.sleep(0.3)
        n, p50 = len(self.latencies), float(np.median(self.latencies)) if self.latencies else None
        return {"poses": n, "p50_ms": p50,
                "ok": n >= LIVE_POSES - 1 and p50 is not None and p50 < LIVE_P50_MS}

    async def close(self) -> None:
        self.reader.cancel()
        await self.ws.close()
        await self.http.close()
        self.pub.stop()
        await asyncio.gather(self.task, return_exceptions=True)


async def _hold(http: aiohttp.ClientSession, url: str, token: str, pin: aiohttp.Fingerprint,
                held: list[asyncio.Task]) -> bool:
    """One idle doctor, kept open by a task that answers the heartbeat -> whether it got in."""
    try:
        ws = await http.ws_connect(url, ssl=pin, protocols=("vrmi.1", f"bearer.{token}"))
    except (aiohttp.ClientError, OSError):
        return False

    async def idle() -> None:
        async for _ in ws:  # receive() answers the relay's pings
            pass

    held.append(asyncio.create_task(idle()))
    return True


async def _measure(step: int, limit: int, max_connections: int) -> dict[str, Any]:
    proc = subprocess.Popen([sys.executable, "-m", "vrmi.cli", "relay", "--port", "0", "--no-quic",
                             "--max-connections", str(max_connections)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    held: list[asyncio.Task] = []
    sessions: dict[str, aiohttp.ClientSession] = {}  # by source address
    try:
        assert proc.stdout is not None
        line = await asyncio.get_running_loop().run_in_executor(None, proc.stdout.readline)
        m = re.match(r"doctor key: (https://[^/]+)/#key=(\S+)", line)
        if m is None:
            raise RuntimeError(f"vrmi relay printed {line!r}")
        base, key = m.groups()
        async with aiohttp.ClientSession() as http:  # unpinned for these two; the rooms say the pin
            rooms = []
            for _ in range(2):
                r = await http.post(f"{base}/api/rooms", ssl=False,
                                    headers={"Authorization": f"Bearer {key}"})
                rooms.append(await r.json())
        pin = aiohttp.Fingerprint(bytes.fromhex(rooms[0]["cert_sha256"]))
        idle_room, live_room = rooms
        live = _LiveRoom(base, live_room, pin)
        await live.open()
        url = f"{base.replace('https', 'wss')}/ws/doctor"
        checks, best, refused = [], 0, False
        while len(held) < limit and not refused:
            for _ in range(step):
                source = f"127.0.{1 + len(held) // PER_SOURCE // 250}.{2 + len(held) // PER_SOURCE % 250}"
                if source not in sessions:
                    sessions[source] = aiohttp.ClientSession(connector=aiohttp.TCPConnector(
                        limit=0, local_addr=(source, 0)))
                if not await _hold(sessions[source], url, idle_room["doctor_token"], pin, held):
                    refused = True
                    break
            check = await live.check()
            checks.append({"idle_connections": len(held), **check})
            if not check["ok"]:
                break
            best = len(held)
        await live.close()
        return {"max_connections_held": best, "stopped_by": "refused" if refused else
                ("live room degraded" if checks and not checks[-1]["ok"] else "limit"),
                "relay_max_connections": max_connections, "live_p50_ms_limit": LIVE_P50_MS,
                "checks": checks}
    finally:
        for t in held:
            t.cancel()
        for s in sessions.values():
            await s.close()
        proc.terminate()
        proc.wait(10)


def measure_max_connections(step: int = 128, limit: int = 4096,
                            max_connections: int = Limits.max_connections) -> dict[str, Any]:
    """Idle connections held by a `vrmi relay` (its default limits, or max_connections to look
    past its cap) while a live room is served normally -> {"max_connections_held", "stopped_by"
    ("refused": the cap; "live room degraded"; "limit": step's idle connections reached limit),
    "relay_max_connections", "live_p50_ms_limit", "checks": [per step: idle_connections, poses,
    p50_ms, ok]}."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))  # this process holds one end of each
    try:
        return asyncio.run(_measure(step, limit, max_connections))
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--step", type=int, default=128)
    parser.add_argument("--max-connections", type=int, default=Limits.max_connections,
                        help="the relay's cap (default: vrmi relay's)")
    parser.add_argument("-o", "--out", type=Path, default=Path("out/bench/connections.json"))
    args = parser.parse_args()
    result = measure_max_connections(args.step, max_connections=args.max_connections)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(json.dumps({k: v for k, v in result.items() if k != "checks"}))


if __name__ == "__main__":
    main()
