"""Live streaming figures: wire size, quantisation error, capture-to-display latency.

    .venv/bin/python bench/live.py [--seconds 12] [-o out/bench/live.json] [--only netem]

Latency is the real chain: `vrmi patient` tracks the synthetic sample video
live (capture time = when a frame is grabbed, paced at the video's rate) and
publishes over WSS or QUIC to a `vrmi relay` subprocess, and the doctor's page
in headless Chromium measures capture-to-display (the animation-frame callback
after the render that first showed the pose), on the server's clock, and
capture-to-arrival (arrival_median_ms: the patient's pipeline, relay and
network; the rest is the page's display). The patient fuses the texture live,
as it does by default; wss_no_texture is the same chain with --no-texture (on
this machine patient, relay and viewer share two cores). Under
emulated loss and delay (5 % loss, 50 ms delay, each direction) the patient
runs in its own network namespace behind a veth pair: tc netem on both ends
where the kernel has sch_netem, else (no netem, no fq here) iptables random
loss plus an NFQUEUE that holds each packet 50 ms (bench/impair.py; needs the
`iptables` package); netem_method says which, netem_check gives ping's RTT and
loss across the veth (and the drops per direction). Where neither can be set up
the figures are null and the reason is recorded (netem_unavailable).
`--only netem` runs just that part and updates it in an existing output file.
texture_bytes: the sample's texture as it travels (WebP; the session keeps the
PNG, texture_png_bytes). rooms_concurrent_tested: rooms relayed at once by one
server (30 Hz synthetic poses each, Python doctors), all checked.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import signal
import ssl
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "src"))

from vrmi.streaming import wire  # noqa: E402

# The `vrmi` command of this checkout (not whatever vrmi is installed), through its own main: its
# errors end in one line and status 2 as a user sees them. CLI.format(command) is the same text.
CLI = "import sys; from vrmi.cli import main; sys.exit(main(sys.argv[1:]))"
NS, VETH_HOST, VETH_NS = "vrmi-bench", "vrmib0", "vrmib1"
HOST_IP, NS_IP = "10.77.0.1", "10.77.0.2"


def vrmi(command, *args, prefix=(), **kw):
    return subprocess.Popen([*prefix, sys.executable, "-c", CLI.format(command), command, *args], **kw)


class Server:
    """`vrmi relay` as a subprocess; rooms made through its API."""

    def __init__(self, host: str, config: Path, port: int | None = None, stderr=subprocess.DEVNULL):
        """port: default any free one on loopback, else 8443 (a fixed one survives a restart);
        stderr: where the relay's JSON log goes."""
        if port is None:
            port = 0 if host == "127.0.0.1" else 8443
        # This checkout's code, whichever environment's vrmi is installed
        env = {"VRMI_CONFIG_DIR": str(config), "PATH": "/usr/bin:/bin", "PYTHONPATH": str(REPO / "src")}
        self.proc = vrmi("relay", "--host", host, "--port", str(port),
                         stdout=subprocess.PIPE, stderr=stderr, text=True, env=env)
        line = self.proc.stdout.readline()
        m = re.match(r"doctor key: (https://[^/]+)/#key=(\S+)", line)
        if not m:
            raise RuntimeError(f"vrmi relay did not start: {line!r}")
        self.base, self.key = m.groups()
        self.ca = ssl.create_default_context(cafile=str(config / "tls" / "cert.pem"))
        self.ca.check_hostname = False

    def room(self) -> dict:
        req = urllib.request.Request(f"{self.base}/api/rooms", method="POST",
                                     headers={"Authorization": f"Bearer {self.key}"})
        with urllib.request.urlopen(req, context=self.ca, timeout=10) as r:
            return json.load(r)

    def close(self):
        self.proc.terminate()
        self.proc.wait(10)


def browser_latency(server: Server, video: Path, transport: str, seconds: float,
                    invite_host: str | None = None, prefix=(), texture: bool = True) -> dict:
    room = server.room()
    invite = room["invite"]
    if invite_host:
        invite = re.sub(r"https://[^/]+", f"https://{invite_host}", invite)
    patient = vrmi("patient", "--source", str(video), "--join", invite, "--transport", transport,
                   "--loop", "--duration", str(seconds + 40), *([] if texture else ["--no-texture"]),
                   prefix=prefix,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        r = subprocess.run(["node", str(REPO / "tests/js/doctor_page.mjs"), room["doctor_link"], "/tmp",
                            "--wait-frames", "30", "--gap-ms", str(int(seconds * 1000)),
                            "--timeout-ms", "60000"], capture_output=True, text=True, timeout=seconds + 120)
    finally:
        patient.terminate()
        patient.wait(20)
    if r.returncode != 0:
        raise RuntimeError(r.stderr[-2000:])
    after = json.loads(r.stdout)["after"]
    lat = np.array(after["latencies"])
    return {"median_ms": float(np.median(lat)), "p90_ms": float(np.percentile(lat, 90)),
            "samples": int(len(lat)), "loss_percent": after["lossPercent"], "fps": after["fps"],
            # capture -> arrival in the page (patient pipeline + relay + network); the rest is
            # the page's wait for an animation frame and its (software) render
            "arrival_median_ms": after["arrivalMedianMs"]}


class Netem:
    """The patient's namespace behind a veth pair, 5 % loss and 50 ms delay each way.

    tc netem on both veth ends where the kernel has sch_netem; else iptables
    random loss + NFQUEUE delay (bench/impair.py). Checked with ping across the
    veth; `why` says why there is none. Always torn down on exit. Another benchmark that
    may run beside this one (on a machine others share) passes its own names, addresses,
    NFQUEUE number and iptables chain: setting up tears down whatever holds these names.
    """

    def __init__(self, ns: str = NS, veths: tuple[str, str] = (VETH_HOST, VETH_NS),
                 ips: tuple[str, str] = (HOST_IP, NS_IP), queue: int = 7, chain: str | None = None):
        self.ns, (self.veth_host, self.veth_ns), (self.host_ip, self.ns_ip) = ns, veths, ips
        self.queue, self.chain = queue, chain
        self.method = self.why = self.impair = None
        self.check: dict = {}

    def __enter__(self):
        self.teardown()
        try:
            self.why = self._setup()
            if self.why is None:
                self.why = self._verify()
        except BaseException:
            self.teardown()
            raise
        if self.why is not None:
            self.teardown()
        return self

    def __exit__(self, *exc):
        self.teardown()

    def _setup(self) -> str | None:
        def sh(*cmd):
            return subprocess.run(cmd, capture_output=True, text=True)
        in_ns = ("ip", "netns", "exec", self.ns)
        steps = [("ip", "netns", "add", self.ns),
                 ("ip", "link", "add", self.veth_host, "type", "veth", "peer", "name", self.veth_ns),
                 ("ip", "link", "set", self.veth_ns, "netns", self.ns),
                 ("ip", "addr", "add", f"{self.host_ip}/24", "dev", self.veth_host),
                 ("ip", "link", "set", self.veth_host, "up"),
                 (*in_ns, "ip", "addr", "add", f"{self.ns_ip}/24", "dev", self.veth_ns),
                 (*in_ns, "ip", "link", "set", self.veth_ns, "up"),
                 (*in_ns, "ip", "link", "set", "lo", "up")]
        for step in steps:
            r = sh(*step)
            if r.returncode != 0:
                return f"`{' '.join(step)}` failed: {r.stderr.strip() or r.returncode}"
        # best effort: one wire packet per skb (no TSO/GSO bursts), so loss is per packet as on a link
        sh("ip", "link", "set", self.veth_host, "gso_max_segs", "1")
        sh(*in_ns, "ip", "link", "set", self.veth_ns, "gso_max_segs", "1")
        impair = ("root", "netem", "delay", "50ms", "loss", "5%")
        netem = [("tc", "qdisc", "add", "dev", self.veth_host, *impair),
                 (*in_ns, "tc", "qdisc", "add", "dev", self.veth_ns, *impair)]
        for step in netem:
            r = sh(*step)
            if r.returncode != 0:
                no_netem = f"`{' '.join(step)}` failed: {r.stderr.strip() or r.returncode}"
                break
        else:
            self.method = "tc netem (delay 50ms loss 5%) on both veth ends"
            return None
        sh("tc", "qdisc", "del", "dev", self.veth_host, "root")
        from impair import Impairment
        try:
            self.impair = Impairment({"to_ns": (self.ns, self.veth_ns), "from_ns": (None, self.veth_host)},
                                     delay_ms=50, loss_percent=5, queue=self.queue,
                                     **({"chain": self.chain} if self.chain else {}))
        except (RuntimeError, OSError) as e:
            return f"{no_netem}; fallback (iptables + NFQUEUE) failed: {e}"
        self.method = ("iptables statistic random 5 % loss + NFQUEUE 50 ms delay, "
                       "at each receiving veth end (bench/impair.py)")
        self.check["no_tc_netem"] = no_netem
        return None

    def _verify(self) -> str | None:
        from impair import ping_check
        before = self.counters()
        self.check.update(ping_check(self.ns, self.host_ip))
        if self.impair:
            self.check["per_direction"] = self.loss_since(before)
        rtt = self.check["rtt_median_ms"]
        if rtt is None or not 90 <= rtt <= 150:
            return f"{self.method}: ping check failed, RTT median {rtt} ms (want ~100): {self.check}"
        return None

    def counters(self) -> dict | None:
        return self.impair.counters() if self.impair else None

    def loss_since(self, before: dict | None) -> dict | None:
        from impair import loss_between
        return loss_between(before, self.counters()) if self.impair else None

    def teardown(self):
        if self.impair is not None:
            self.impair.close()
            self.impair = None
        subprocess.run(["ip", "link", "del", self.veth_host], capture_output=True)
        subprocess.run(["ip", "netns", "del", self.ns], capture_output=True)


# A synthetic hand stream: 21 joints, 16 of them moving, 30 Hz.
STREAM = {"hand_model": "anny", "side": "right", "joint_names": [f"j{i}" for i in range(21)],
          "moving": list(range(16)), "fps": 30.0}


async def doctor_socket(http, base: str, room: dict):
    """A doctor's WSS connection to room (a POST /api/rooms answer), the certificate pinned."""
    import aiohttp

    pin = aiohttp.Fingerprint(bytes.fromhex(room["cert_sha256"]))
    return await http.ws_connect(f"{base.replace('https', 'wss')}/ws/doctor", ssl=pin,
                                 protocols=("vrmi.1", f"bearer.{room['doctor_token']}"))


def start_publisher(invite: str, stream: dict = STREAM):
    """A real Publisher for the invitation, its hello set, running -> (publisher, its task)."""
    from vrmi.streaming.invitation import parse_invitation, tls_for
    from vrmi.streaming.publisher import Publisher

    inv = parse_invitation(invite)
    p = Publisher(inv, tls_for(inv))
    p.set_stream(stream)
    return p, asyncio.create_task(p.run())


async def publish_synthetic(p, k: int, seconds: float, fps: float = 30.0) -> int:
    """Identity poses at fps for seconds, wrist x = k cm (which room's they are) -> frames published.

    Paced on an absolute schedule, so a late wake-up does not slow the stream down."""
    q = np.tile([0.0, 0.0, 0.0, 1.0], (16, 1))
    start, n = time.monotonic(), int(seconds * fps)
    for i in range(n):
        p.publish_pose(wire.WirePose(i, p.clock_us(), True, 1.0, np.array([k / 100, 0, 0.4]), q))
        await asyncio.sleep(max(0.0, start + (i + 1) / fps - time.monotonic()))
    return n


async def watch(ws, seconds: float, on_pose, on_control=None) -> None:
    """Read a doctor's socket for seconds: on_pose(frame, arrival µs) for each pose frame,
    on_control(message) for each control message; returns early when the socket closes."""
    import aiohttp

    end = time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            m = await asyncio.wait_for(ws.receive(), max(0.01, end - time.monotonic()))
        except TimeoutError:
            break
        if m.type != aiohttp.WSMsgType.BINARY:
            if m.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.ERROR):
                break
            continue
        kind = wire.message_type(m.data)
        if kind == wire.POSE:
            on_pose(wire.decode_pose(m.data), time.time_ns() // 1000)
        elif kind == wire.CONTROL and on_control is not None:
            on_control(wire.decode_control(m.data))


async def concurrent_rooms(server: Server, rooms: int, seconds: float) -> dict:
    import aiohttp

    infos = [server.room() for _ in range(rooms)]
    lat: list[int] = []
    wrong = 0

    def seen(k):
        def on_pose(f, arrival_us):
            nonlocal wrong
            lat.append(arrival_us - f.capture_us)
            wrong += abs(f.translation[0] - k / 100) > 1e-3
        return on_pose

    async with aiohttp.ClientSession() as http:
        docs = [await doctor_socket(http, server.base, r) for r in infos]
        pubs = [start_publisher(r["invite"]) for r in infos]
        await asyncio.gather(*(p.connected.wait() for p, _ in pubs))
        await asyncio.gather(*(publish_synthetic(p, k, seconds) for k, (p, _) in enumerate(pubs)),
                             *(watch(ws, seconds, seen(k)) for k, ws in enumerate(docs)))
        for p, t in pubs:
            p.stop()
            await t
        for ws in docs:
            await ws.close()
    return {"rooms": rooms, "frames": len(lat), "frames_in_wrong_room": int(wrong),
            "relay_median_ms": float(np.median(lat)) / 1000}


def texture_figures(png: Path) -> dict:
    """What `vrmi patient --texture` / `vrmi upload` send for the sample's texture PNG."""
    from vrmi.pipeline.transmission import texture_from_file, transmission_texture

    if not png.exists():
        return {"texture_bytes": None}
    data, quality = transmission_texture(*texture_from_file(png.read_bytes()))
    return {"texture_bytes": len(data), "texture_format": f"webp q{quality}",
            "texture_png_bytes": png.stat().st_size}


def netem_figures(video: Path, work: Path, seconds: float) -> tuple[dict, dict]:
    """latency_*_netem_median_ms (+ netem_method / netem_check, or netem_unavailable) and their detail."""
    result, detail = {}, {}
    with Netem() as net:
        if net.why is not None:
            result["latency_wss_netem_median_ms"] = result["latency_quic_netem_median_ms"] = None
            result["netem_unavailable"] = net.why
            return result, detail
        result["netem_method"], result["netem_check"] = net.method, net.check
        print("netem", net.method, net.check, flush=True)
        server = Server(HOST_IP, work / "config-netem")
        try:
            for transport in ("wss", "quic"):
                before = net.counters()
                d = browser_latency(server, video, transport, seconds, invite_host=f"{HOST_IP}:8443",
                                    prefix=("ip", "netns", "exec", NS))
                if before is not None:
                    d["impairment"] = net.loss_since(before)
                detail[f"{transport}_netem"] = d
                result[f"latency_{transport}_netem_median_ms"] = d["median_ms"]
                print(f"{transport}_netem", d, flush=True)
        finally:
            server.close()
    return result, detail


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--output", default=str(REPO / "out/bench/live.json"))
    ap.add_argument("--seconds", type=float, default=12.0, help="measured seconds per run")
    ap.add_argument("--rooms", type=int, default=20)
    ap.add_argument("--only", choices=["netem"],
                    help="run only this part, updating its keys in an existing output file")
    args = ap.parse_args()
    # SIGTERM unwinds like Ctrl-C, so the namespace and the impairment are always torn down
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    work = out.parent / "live-work"
    work.mkdir(exist_ok=True)
    video = REPO / "out/demo/sample/video.mp4"
    if not video.exists():
        subprocess.run([sys.executable, "-c", CLI.format("synth"), "synth", "-o", str(work / "sample")],
                       check=True)
        video = work / "sample" / "video.mp4"
    texture = video.parent / "texture.png"

    if args.only == "netem":
        result = json.loads(out.read_text()) if out.exists() else {}
        detail = result.pop("detail", {})
        for k in ("netem_unavailable", "netem_method", "netem_check"):
            result.pop(k, None)
        for k in ("wss_netem", "quic_netem"):
            detail.pop(k, None)
    else:
        rng = np.random.default_rng(0)
        q = rng.normal(size=(200_000, 4))
        frame = wire.encode_pose(wire.WirePose(0, 0, True, 1.0, np.zeros(3),
                                               q[:16] / np.linalg.norm(q[:16], axis=1, keepdims=True)))
        result = {"pose_bytes_per_frame": len(frame),
                  "quaternion_error_deg_max": float(wire.quaternion_error_deg(q).max()),
                  **texture_figures(texture),
                  "host": {"cpus": os.cpu_count(), "browser": "headless Chromium, SwiftShader WebGL"}}
        server = Server("127.0.0.1", work / "config")
        try:
            detail = {}
            for transport in ("wss", "quic"):
                detail[transport] = browser_latency(server, video, transport, args.seconds)
                result[f"latency_{transport}_median_ms"] = detail[transport]["median_ms"]
                print(transport, detail[transport], flush=True)
            # What the patient's live texture fusion costs when everything shares two cores.
            detail["wss_no_texture"] = browser_latency(server, video, "wss", args.seconds, texture=False)
            print("wss_no_texture", detail["wss_no_texture"], flush=True)
            rooms = asyncio.run(concurrent_rooms(server, args.rooms, 5.0))
            print("rooms", rooms, flush=True)
            result["rooms_concurrent_tested"] = rooms["rooms"] if rooms["frames_in_wrong_room"] == 0 else 0
            detail["rooms"] = rooms
        finally:
            server.close()

    figures, netem_detail = netem_figures(video, work, args.seconds)
    result.update(figures)
    detail.update(netem_detail)
    result["detail"] = detail
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "detail"}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
