"""Soak: many rooms live at 30 fps with doctors watching and uploads at the same time, for minutes,
under 5 % loss and 50 ms delay each way; the relay's memory and CPU over time.

    .venv/bin/python bench/soak.py [--minutes 3] [--rooms 20] [--upload-gap-s 5] [-o out/bench/soak.json]

One `vrmi relay` subprocess (bench/live.py's Server). The patients and doctors of the live rooms
are one driver process (this file, --driver) in bench/live.py's network namespace, behind the
veth pair with its impairment (tc netem, else bench/impair.py's iptables loss + NFQUEUE delay),
so both legs cross the impaired link: each room has a real Publisher sending synthetic 30 Hz
pose frames (wrist x marks the room) and a WSS doctor reading them. Beside them, real `vrmi
upload` processes (also in the namespace) send a real session (`vrmi synth` + `vrmi process`,
made once) one after another, each to a fresh room that a doctor on the host watches; once an
upload says it is delivered, the doctor fetches every blob it was acknowledged for and checks
its SHA-256 (then the room is closed, so the relay's memory measures leaks, not rooms).
Where no impairment can be set up the run goes on over loopback and says why (impairment_unavailable).

Figures: latency_ms (capture on the server's clock -> the doctor's socket, percentiles over
every pose), acknowledged_lost (blobs the relay acknowledged with `stored` that the doctor
could not fetch whole), per-room pose accounting (published, superseded at the sender or at the
relay's latest-wins outbox, received, unaccounted: poses are unreliable by design, so the check
is that every pose is either delivered or counted as superseded), the relay's RSS and CPU
sampled every second (rss_growth_mb: the median of the last fifth of the run minus the median
of the second tenth, after warm-up), its open file descriptors.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np

from live import CLI, REPO, Netem, Server, doctor_socket, publish_synthetic, start_publisher, vrmi, watch

UPLOAD_TIMEOUT_S = 300.0


def soak_netem() -> Netem:
    """bench/live.py's namespace and impairment under names of the soak's own: another benchmark
    (or an engineer's run of one) beside it tears down only what holds its own names."""
    return Netem("vrmi-soak", ("vrmis0", "vrmis1"), ("10.78.0.1", "10.78.0.2"), queue=8, chain="VRMI_SOAK")


# --- shared with bench/crash.py ---------------------------------------------------------------

def sample_session(work: Path) -> tuple[Path, Path]:
    """(the sample video, a session of it): `vrmi synth` and `vrmi process` run once, kept in work."""
    video, session = work / "sample" / "video.mp4", work / "session.mcap"
    if not video.exists():
        subprocess.run([sys.executable, "-c", CLI.format("synth"), "synth", "-o", str(work / "sample")],
                       check=True, stdout=subprocess.DEVNULL)
    if not session.exists():
        subprocess.run([sys.executable, "-c", CLI.format("process"), "process", str(video), "-o",
                        str(session)], check=True, stdout=subprocess.DEVNULL)
    return video, session


def upload_digests(session: Path) -> dict[str, str]:
    """{blob: SHA-256 hex} of what `vrmi upload session` sends (prepare_upload is deterministic)."""
    from vrmi.pipeline.upload import prepare_upload

    return {k: hashlib.sha256(v).hexdigest() for k, v in prepare_upload(session).blobs.items()}


def rehost(link: str, host: str | None) -> str:
    """An invitation or base URL pointing at host ("IP:PORT") instead; None keeps it."""
    return re.sub(r"https://[^/#]+", f"https://{host}", link, count=1) if host else link


def doctor_get(server: Server, token: str, path: str) -> tuple[int, bytes]:
    """GET path on the relay with a doctor's token -> (status, body)."""
    req = urllib.request.Request(f"{server.base}{path}", headers={"Authorization": f"Bearer {token}"})
    try:
        with urllib.request.urlopen(req, context=server.ca, timeout=30) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()
    except OSError as e:
        return 0, str(e).encode()


def close_room(server: Server, token: str) -> None:
    req = urllib.request.Request(f"{server.base}/api/room", method="DELETE",
                                 headers={"Authorization": f"Bearer {token}"})
    with urllib.request.urlopen(req, context=server.ca, timeout=30):
        pass


def acknowledged(stdout: str, prefix: str = "upload") -> list[str]:
    """The blobs a `vrmi upload`'s event lines say the relay acknowledged (`stored`)."""
    names = []
    for line in stdout.splitlines():
        try:
            e = json.loads(line)
        except ValueError:
            continue
        if isinstance(e, dict) and e.get("event") == f"{prefix}_blob_stored":
            names.append(e["blob"])
    return names


def fetch_lost(server: Server, token: str, blobs: dict[str, str]) -> dict[str, str]:
    """{name: sha256 hex} the doctor should be able to fetch -> {name: why not} for those it cannot."""
    lost = {}
    for name, digest in blobs.items():
        status, body = doctor_get(server, token, f"/api/room/blob/{name}")
        if status != 200:
            lost[name] = f"HTTP {status}"
        elif hashlib.sha256(body).hexdigest() != digest:
            lost[name] = f"{len(body)} bytes that are not the blob acknowledged"
    return lost


def log_summary(path: Path) -> dict:
    """The relay's JSON log: lines, errors, and lines that are not JSON (a traceback)."""
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    events = [json.loads(line) for line in lines if line.startswith("{")]
    return {"lines": len(lines), "errors": sum(e.get("level") in ("error", "critical") for e in events),
            "not_json": len(lines) - len(events)}


def percentiles(values, qs=(50, 90, 99)) -> dict:
    if len(values) == 0:
        return {f"p{q}": None for q in qs}
    return {f"p{q}": float(np.percentile(values, q)) for q in qs}


class ProcSampler:
    """A process's RSS (MB), CPU (% of one core) and open descriptors, from /proc, once a second."""

    def __init__(self, pid: int, every_s: float = 1.0):
        self.pid, self.every_s, self.samples = pid, every_s, []
        self._tick = os.sysconf("SC_CLK_TCK")

    def read(self) -> tuple[float, float, int]:
        status = Path(f"/proc/{self.pid}/status").read_text()
        rss_mb = int(re.search(r"VmRSS:\s+(\d+)", status)[1]) / 1024
        fields = Path(f"/proc/{self.pid}/stat").read_text().rsplit(")", 1)[1].split()
        cpu_s = (int(fields[11]) + int(fields[12])) / self._tick  # utime + stime
        return rss_mb, cpu_s, len(os.listdir(f"/proc/{self.pid}/fd"))

    async def run(self):
        t0 = time.monotonic()
        while True:
            await asyncio.sleep(self.every_s)
            try:
                rss, cpu, fds = self.read()
            except (OSError, TypeError):
                return  # the process has gone
            t = time.monotonic() - t0
            self.samples.append((t, rss, cpu, fds))

    def summary(self) -> dict:
        s = np.array(self.samples) if self.samples else np.zeros((0, 4))
        n = len(s)
        if n < 10:
            return {"samples": n, "rss_growth_mb": None}
        early, late = s[n // 10: n // 5], s[-max(1, n // 5):]
        cpu = np.diff(s[:, 2]) / np.diff(s[:, 0]) * 100
        step = max(1, n // 30)  # a timeline of about 30 points
        return {"samples": n, "rss_growth_mb": float(np.median(late[:, 1]) - np.median(early[:, 1])),
                "rss_mb_start": float(np.median(early[:, 1])), "rss_mb_end": float(np.median(late[:, 1])),
                "rss_mb_max": float(s[:, 1].max()), "cpu_percent": percentiles(cpu),
                "fds_start": int(early[0, 3]), "fds_end": int(s[-1, 3]),
                "timeline": [{"t_s": round(t, 1), "rss_mb": round(r, 2), "fds": int(f)}
                             for t, r, _, f in s[::step]]}


# --- the driver: patients and doctors of the live rooms (in the namespace) ----------------------

async def drive(rooms: list[dict], base: str, seconds: float) -> dict:
    """Publish to and watch every room for seconds -> latencies and each room's pose accounting."""
    import aiohttp

    lat: list[int] = []
    per = [{"received": 0, "wrong_room": 0, "out_of_order": 0, "last_seq": -1} for _ in rooms]

    def on_pose(k):
        def seen(f, arrival_us):
            r = per[k]
            lat.append(int(arrival_us - f.capture_us))
            r["received"] += 1
            r["wrong_room"] += int(abs(f.translation[0] - k / 100) > 1e-3)
            r["out_of_order"] += int(f.seq <= r["last_seq"])
            r["last_seq"] = f.seq
        return seen

    async with aiohttp.ClientSession() as http:
        docs = [await doctor_socket(http, base, r) for r in rooms]
        pubs = [start_publisher(r["invite"]) for r in rooms]
        await asyncio.wait_for(asyncio.gather(*(p.connected.wait() for p, _ in pubs)), 120)
        # The doctors read 3 s past the last pose: what is still on the way is delivered, not lost.
        published, *_ = await asyncio.gather(
            asyncio.gather(*(publish_synthetic(p, k, seconds) for k, (p, _) in enumerate(pubs))),
            *(watch(ws, seconds + 3, on_pose(k)) for k, ws in enumerate(docs)))
        for p, t in pubs:
            p.stop()
            await t
        for ws in docs:
            await ws.close()
        await asyncio.sleep(1)  # the relay counts a doctor's superseded poses when it has left
        for k, r in enumerate(rooms):
            pin = aiohttp.Fingerprint(bytes.fromhex(r["cert_sha256"]))
            async with http.get(f"{base}/api/room", ssl=pin,
                                headers={"Authorization": f"Bearer {r['doctor_token']}"}) as resp:
                stats = (await resp.json())["stats"]
            p = pubs[k][0]
            per[k].update(published=published[k], sent=p.stats["poses_sent"],
                          superseded_at_sender=p.stats["poses_replaced"],
                          connections=p.stats["connections"], relay_in=stats.get("poses_in", 0),
                          relay_stale=stats.get("poses_stale", 0),
                          superseded_at_relay=stats.get("poses_replaced", 0))
            del per[k]["last_seq"]
    for r in per:
        # The sender keeps one newest pose unsent when it stops; the rest is sent or superseded.
        r["unaccounted_at_sender"] = r["published"] - r["sent"] - r["superseded_at_sender"] - 1
        r["lost_in_transit"] = r["sent"] - r["relay_in"] - r["relay_stale"]
        r["unaccounted_at_relay"] = r["relay_in"] - r["superseded_at_relay"] - r["received"]
    return {"latency_us": lat, "rooms": per}


def driver_main(rooms_file: Path, seconds: float, result: Path) -> int:
    spec = json.loads(rooms_file.read_text())
    out = asyncio.run(drive(spec["rooms"], spec["base"], seconds))
    result.write_text(json.dumps(out))
    return 0


# --- uploads (from the host: the relay's side; the upload itself in the namespace) -------------

async def upload_once(server: Server, session: Path, expected: dict[str, str], prefix, invite_host) -> dict:
    """One real `vrmi upload` to a fresh room, watched by a doctor -> what was acknowledged and lost."""
    import aiohttp

    room = await asyncio.to_thread(server.room)
    notices: dict[str, str] = {}

    def on_control(m):
        if m.get("kind") == "blob":
            notices[m["blob"]] = m["sha256"]

    async with aiohttp.ClientSession() as http:
        ws = await doctor_socket(http, server.base, room)
        watcher = asyncio.create_task(watch(ws, UPLOAD_TIMEOUT_S + 30, lambda f, a: None, on_control))
        began = time.monotonic()
        proc = vrmi("upload", str(session), "--join", rehost(room["invite"], invite_host),
                    "--timeout", str(UPLOAD_TIMEOUT_S), prefix=prefix, stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE, text=True)
        try:
            out, err = await asyncio.to_thread(proc.communicate)
        finally:  # cancelled (the run is stopping): end the upload, or its thread waits it out
            if proc.poll() is None:
                proc.kill()
        seconds = time.monotonic() - began
        acked = acknowledged(out)
        lost = await asyncio.to_thread(fetch_lost, server, room["doctor_token"],
                                       {b: expected[b] for b in acked})
        await asyncio.sleep(0.5)  # the doctor's `blob` notices are on their way
        watcher.cancel()
        await ws.close()
    await asyncio.to_thread(close_room, server, room["doctor_token"])
    return {"rc": proc.returncode, "seconds": seconds, "acknowledged": acked, "lost": lost,
            "notices_missing": sorted(b for b in acked if notices.get(b) != expected[b]),
            **({"stderr": err.strip()[-300:]} if proc.returncode else {})}


async def uploads_until(deadline: float, gap_s: float, *args) -> list[dict]:
    done = []
    while time.monotonic() < deadline:
        done.append(await upload_once(*args))
        await asyncio.sleep(min(gap_s, max(0.0, deadline - time.monotonic())))
    return done


# --- the run -------------------------------------------------------------------------------------

async def soak(server: Server, rooms: int, seconds: float, gap_s: float, session: Path, work: Path,
               prefix, invite_host) -> dict:
    expected = await asyncio.to_thread(upload_digests, session)
    infos = [server.room() for _ in range(rooms)]
    for r in infos:
        r["invite"] = rehost(r["invite"], invite_host)
    spec, result = work / "rooms.json", work / "driver.json"
    spec.write_text(json.dumps({"base": rehost(server.base, invite_host), "rooms": infos}))
    result.unlink(missing_ok=True)
    sampler = ProcSampler(server.proc.pid)
    sampling = asyncio.create_task(sampler.run())
    driver = subprocess.Popen([*prefix, sys.executable, __file__, "--driver", str(spec), "--seconds",
                               str(seconds), "--result", str(result)])
    uploads = await uploads_until(time.monotonic() + seconds, gap_s, server, session, expected, prefix,
                                  invite_host)
    rc = await asyncio.to_thread(driver.wait)
    sampling.cancel()
    if rc != 0 or not result.exists():
        raise RuntimeError(f"the soak driver failed (exit status {rc})")
    live = json.loads(result.read_text())
    lat_ms = np.array(live["latency_us"]) / 1000
    per = live["rooms"]

    def total(key):
        return int(sum(r[key] for r in per))

    acked = sum(len(u["acknowledged"]) for u in uploads)
    return {
        "latency_ms": {**percentiles(lat_ms, (50, 90, 99, 99.9)), "max": float(lat_ms.max()) if len(lat_ms)
                       else None, "samples": int(len(lat_ms))},
        "acknowledged_lost": sum(len(u["lost"]) for u in uploads),
        "uploads": {"done": len(uploads), "failed": sum(u["rc"] != 0 for u in uploads),
                    "blobs_acknowledged": acked,
                    "blob_notices_missing": sum(len(u["notices_missing"]) for u in uploads),
                    "seconds": percentiles([u["seconds"] for u in uploads]),
                    "problems": [u for u in uploads if u["rc"] or u["lost"] or u["notices_missing"]]},
        "poses": {k: total(k) for k in ("published", "sent", "superseded_at_sender", "relay_in",
                                        "relay_stale", "superseded_at_relay", "received",
                                        "wrong_room", "out_of_order", "lost_in_transit")}
                 | {"unaccounted": sum(max(0, r["unaccounted_at_sender"]) + max(0, r["lost_in_transit"])
                                       + max(0, r["unaccounted_at_relay"] - 1) for r in per),
                    "reconnections": sum(r["connections"] - 1 for r in per),
                    "received_per_room_per_s": percentiles([r["received"] / seconds for r in per])},
        "relay": sampler.summary(),
        "rooms_detail": per,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--output", default=str(REPO / "out/bench/soak.json"))
    ap.add_argument("--minutes", type=float, default=3.0)
    ap.add_argument("--rooms", type=int, default=20, help="live rooms (patient + doctor each)")
    ap.add_argument("--upload-gap-s", type=float, default=5.0, help="pause between two uploads")
    ap.add_argument("--no-impairment", action="store_true", help="loopback, no loss or delay")
    ap.add_argument("--driver", type=Path, help=argparse.SUPPRESS)  # the live rooms' process
    ap.add_argument("--seconds", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--result", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.driver:
        return driver_main(args.driver, args.seconds, args.result)
    # SIGTERM unwinds like Ctrl-C, so the namespace and the impairment are always torn down
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    out = Path(args.output)
    work = out.parent / "soak-work"
    work.mkdir(parents=True, exist_ok=True)
    _, session = sample_session(work)
    seconds = args.minutes * 60
    result: dict = {"rooms": args.rooms, "minutes": args.minutes, "fps": 30,
                    "host": {"cpus": os.cpu_count()}}
    with contextlib.nullcontext() if args.no_impairment else soak_netem() as net:
        if net is None or net.why is not None:
            result["impairment_unavailable"] = "--no-impairment" if net is None else net.why
            host, prefix, invite_host = "127.0.0.1", (), None
        else:
            result["impairment"], result["impairment_check"] = net.method, net.check
            host, prefix, invite_host = net.host_ip, ("ip", "netns", "exec", net.ns), f"{net.host_ip}:8443"
        log = (work / "relay.log").open("w")
        server = Server(host, work / "config", stderr=log)
        try:
            before = net.counters() if net else None
            result.update(asyncio.run(soak(server, args.rooms, seconds, args.upload_gap_s, session, work,
                                           prefix, invite_host)))
            if before is not None:
                result["impairment_measured"] = net.loss_since(before)
        finally:
            server.close()
            log.close()
    result["relay_log"] = log_summary(work / "relay.log")
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k not in ("rooms_detail", "relay")}, indent=2))
    print(json.dumps({k: v for k, v in result["relay"].items() if k != "timeline"}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
