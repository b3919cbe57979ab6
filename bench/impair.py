"""Loss and delay on the bench's veth pair where the kernel has no `sch_netem`.

    python bench/impair.py --queue 7 --delay-ms 50     # the delay daemon (live.py starts it)

Each direction is impaired where it arrives (the namespace's end for server ->
patient, the host's end for patient -> server): iptables in the kernel (raw
table, PREROUTING, `-m statistic --mode random --probability 0.05 -j DROP`)
loses 5 %, and the packets that survive go to an NFQUEUE (`-j NFQUEUE`); the
kernel holds them and this daemon (one per namespace, no dependencies, raw
nfnetlink) gives the accept verdict 50 ms after each arrived, in order, so the
real TCP and UDP stacks on both sides see the loss and the delay. Kernels with
`sch_netem` don't need this (live.py uses netem there; it also limits GSO to
one segment per skb on both veth ends, so loss is per wire packet).
"""

from __future__ import annotations

import argparse
import collections
import errno
import os
import re
import select
import socket
import statistics
import struct
import subprocess
import sys
import time

NETLINK_NETFILTER = 12
NFQ = 3 << 8  # NFNL_SUBSYS_QUEUE
MSG_PACKET, MSG_CONFIG, MSG_VERDICT_BATCH = NFQ | 0, NFQ | 2, NFQ | 3
NLM_F_REQUEST, NLM_F_ACK, NLMSG_ERROR = 1, 4, 2
CFG_CMD, CFG_PARAMS, CFG_QUEUE_MAXLEN, CFG_MASK, CFG_FLAGS = 1, 2, 3, 4, 5
CMD_BIND, COPY_META, F_GSO = 1, 1, 4
PACKET_HDR, VERDICT_HDR, NF_ACCEPT = 1, 2, 1


def _attr(kind: int, data: bytes) -> bytes:
    a = struct.pack("=HH", 4 + len(data), kind) + data
    return a + b"\0" * (-len(a) % 4)


def _msg(kind: int, queue: int, attrs: bytes, flags: int = NLM_F_REQUEST, seq: int = 0) -> bytes:
    body = struct.pack("=BBH", socket.AF_UNSPEC, 0, socket.htons(queue)) + attrs
    return struct.pack("=IHHII", 16 + len(body), kind, flags, seq, 0) + body


def _config(sock, queue: int, *attrs: bytes):
    sock.send(_msg(MSG_CONFIG, queue, b"".join(attrs), NLM_F_REQUEST | NLM_F_ACK))
    data = sock.recv(65536)
    length, kind = struct.unpack_from("=IH", data)
    if kind == NLMSG_ERROR and (err := struct.unpack_from("=i", data, 16)[0]) != 0:
        raise OSError(-err, f"nfqueue config: {os.strerror(-err)}")


def delay_daemon(queue: int, delay_s: float):
    """Bind NFQUEUE `queue`; accept each packet `delay_s` after it arrived (FIFO)."""
    sock = socket.socket(socket.AF_NETLINK, socket.SOCK_RAW, NETLINK_NETFILTER)
    sock.setsockopt(socket.SOL_SOCKET, 33, 8 << 20)  # SO_RCVBUFFORCE (root)
    sock.bind((0, 0))
    _config(sock, queue, _attr(CFG_CMD, struct.pack("!BBH", CMD_BIND, 0, socket.AF_INET)))
    _config(sock, queue, _attr(CFG_PARAMS, struct.pack("!IB", 0, COPY_META)),
            _attr(CFG_QUEUE_MAXLEN, struct.pack("!I", 20000)),
            _attr(CFG_FLAGS, struct.pack("!I", F_GSO)), _attr(CFG_MASK, struct.pack("!I", F_GSO)))
    try:  # release times matter more than anything else on a 2-core machine
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    except OSError:
        pass
    sock.setblocking(False)
    print("ready", flush=True)
    held: collections.deque[tuple[float, int]] = collections.deque()
    while True:
        timeout = max(0.0, held[0][0] - time.monotonic()) if held else None
        if select.select([sock], [], [], timeout)[0]:
            while True:
                try:
                    data = sock.recv(1 << 20)
                except BlockingIOError:
                    break
                # ENOBUFS: notifications lost; the batch verdict still releases those packets
                except OSError as e:
                    if e.errno != errno.ENOBUFS:
                        raise
                    continue
                due = time.monotonic() + delay_s
                off = 0
                while off + 16 <= len(data):
                    length, kind = struct.unpack_from("=IH", data, off)
                    if length < 16:
                        break
                    if kind == MSG_PACKET:
                        a = off + 20
                        while a + 4 <= off + length:
                            alen, atype = struct.unpack_from("=HH", data, a)
                            if alen < 4:
                                break
                            if atype & 0x3FFF == PACKET_HDR:
                                held.append((due, struct.unpack_from("!I", data, a + 4)[0]))
                                break
                            a += (alen + 3) & ~3
                    off += (length + 3) & ~3
        now, last = time.monotonic(), None
        while held and held[0][0] <= now:
            last = held.popleft()[1]
        if last is not None:  # ids are in arrival order: one verdict for all due
            sock.send(_msg(MSG_VERDICT_BATCH, queue, _attr(VERDICT_HDR, struct.pack("!II", NF_ACCEPT, last))))


CHAIN = "VRMI_IMPAIR"


def _in(ns: str | None) -> tuple[str, ...]:
    return ("ip", "netns", "exec", ns) if ns else ()


def _ipt(ns: str | None, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*_in(ns), "iptables", "-w", "5", "-t", "raw", *args],
                          capture_output=True, text=True)


def loss_between(before: dict, after: dict) -> dict:
    r = {}
    for name in after:
        n = after[name]["packets"] - before.get(name, {}).get("packets", 0)
        d = after[name]["dropped"] - before.get(name, {}).get("dropped", 0)
        r[name] = {"packets": n, "dropped": d, "loss_percent": 100 * d / n if n else None}
    return r


class Impairment:
    """Loss and delay on the packets arriving at each of `ends` ({direction: (netns or None, dev)}).

    In that namespace, iptables (raw PREROUTING, `-i dev`) drops `loss_percent`
    at random and queues the rest to an NFQUEUE whose daemon accepts each
    `delay_ms` later. At the receiving end, after the sender's stack has let go
    of the packet: a drop there is a loss on the wire, not a send error (a DROP
    in OUTPUT makes sendto() fail with EPERM and TCP simply send again), and
    held packets don't count against the sending socket (TCP small queues).
    """

    def __init__(self, ends: dict[str, tuple[str | None, str]], delay_ms: float = 50,
                 loss_percent: float = 5, queue: int = 7, chain: str = CHAIN):
        self.ends, self.procs, self.chain = ends, [], chain
        self.close()
        for ns, dev in ends.values():
            daemon = [sys.executable, __file__, "--queue", str(queue), "--delay-ms", str(delay_ms)]
            p = subprocess.Popen([*_in(ns), *daemon], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True)
            self.procs.append(p)
            line = p.stdout.readline().strip()
            if line != "ready":
                self.close()
                why = line or p.stderr.read().strip()[-300:]
                raise RuntimeError(f"nfqueue delay daemon did not start: {why}")
            for cmd in (("-N", chain),
                        ("-A", chain, "-m", "statistic", "--mode", "random",
                         "--probability", str(loss_percent / 100), "-j", "DROP"),
                        ("-A", chain, "-j", "NFQUEUE", "--queue-num", str(queue)),
                        ("-I", "PREROUTING", "-i", dev, "-j", chain)):
                r = _ipt(ns, *cmd)
                if r.returncode != 0:
                    self.close()
                    where = f" in {ns}" if ns else ""
                    raise RuntimeError(f"`iptables -t raw {' '.join(cmd)}`{where} failed: "
                                       f"{r.stderr.strip() or r.returncode}")

    def counters(self) -> dict:
        """Packets arrived / dropped per direction so far (iptables rule counters)."""
        r = {}
        for name, (ns, dev) in self.ends.items():
            out = subprocess.run([*_in(ns), "iptables-save", "-c", "-t", "raw"],
                                 capture_output=True, text=True, check=True).stdout
            seen = re.search(rf"^\[(\d+):\d+\] -A PREROUTING -i {dev} -j {self.chain}$", out, re.M)
            drop = re.search(rf"^\[(\d+):\d+\] -A {self.chain} .*-j DROP$", out, re.M)
            r[name] = {"packets": int(seen[1]) if seen else 0, "dropped": int(drop[1]) if drop else 0}
        return r

    def close(self):
        for ns, dev in self.ends.values():
            while _ipt(ns, "-D", "PREROUTING", "-i", dev, "-j", self.chain).returncode == 0:
                pass
            _ipt(ns, "-F", self.chain)
            _ipt(ns, "-X", self.chain)
        for p in self.procs:
            p.terminate()
            p.wait(5)
        self.procs = []


def ping_check(ns: str, target: str, count: int = 500, interval: float = 0.01) -> dict:
    """ping from namespace `ns`: RTT median/p90 (ms) and loss (%); the round trip crosses both directions.

    -U: user-to-user time; ping's default (the kernel's receive timestamp) stops the clock before
    the last NFQUEUE hold.
    """
    r = subprocess.run(["ip", "netns", "exec", ns, "ping", "-n", "-U", "-i", str(interval), "-c", str(count),
                        "-W", "2", target], capture_output=True, text=True, timeout=count * interval + 30)
    rtt = [float(x) for x in re.findall(r"time=([\d.]+) ms", r.stdout)]
    if not rtt:
        return {"pings": count, "replies": 0, "rtt_median_ms": None,
                "error": (r.stderr or r.stdout).strip()[-300:]}
    return {"pings": count, "replies": len(rtt), "rtt_median_ms": statistics.median(rtt),
            "rtt_p90_ms": statistics.quantiles(rtt, n=10)[-1] if len(rtt) > 1 else rtt[0],
            "rtt_min_ms": min(rtt), "rtt_max_ms": max(rtt),
            "round_trip_loss_percent": 100 * (count - len(rtt)) / count}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--queue", type=int, default=7)
    ap.add_argument("--delay-ms", type=float, default=50)
    a = ap.parse_args()
    try:
        delay_daemon(a.queue, a.delay_ms / 1000)
    except KeyboardInterrupt:
        pass
