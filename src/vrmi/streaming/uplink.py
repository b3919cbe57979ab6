"""The patient's side: keep a stream published to a room across broken connections.

A Publisher holds what the room should have (the stream's hello, the newest
pose, blobs not yet stored) and replays it on every (re)connection: poses are
latest-wins, blobs resume from the chunks the server still lacks. Capture
times are put on the server's clock, estimated NTP-style from pings (the
offset from the lowest-round-trip sample of the last few), so a doctor on
another machine can measure capture-to-display latency.
"""

from __future__ import annotations

import asyncio
import hashlib
import itertools
import json
import ssl
import time
from collections import Counter, deque
from dataclasses import dataclass
from urllib.parse import parse_qs, urlsplit

import aiohttp

from vrmi.errors import VrmiError
from vrmi.streaming import wire


@dataclass(frozen=True)
class Invitation:
    base_url: str  # https://host:port
    token: str | None
    code: str | None
    fingerprint: str | None  # the server certificate's SHA-256, hex, to pin


def parse_invitation(text: str, server: str | None = None) -> Invitation:
    """An invitation link (https://HOST:PORT/join#token=...&fp=...), or a short code
    ABCD-EFGH with server= the server's address (https://HOST:PORT[#fp=...])."""
    text = text.strip()
    if "://" not in text:
        if not server:
            raise VrmiError("a short code needs --server https://HOST:PORT")
        url, code, token = urlsplit(server), text.upper(), None
    else:
        url, code = urlsplit(text), None
        token = (parse_qs(url.fragment).get("token") or [None])[0]
        if not token:
            raise VrmiError("invitation link has no token (expected ...#token=...&fp=...)")
    if url.scheme != "https" or not url.hostname:
        raise VrmiError(f"invitation: {url.scheme}://{url.hostname} is not an https:// server")
    fp = (parse_qs(url.fragment).get("fp") or [None])[0]
    if fp is not None and (len(fp) != 64 or any(c not in "0123456789abcdef" for c in fp.lower())):
        raise VrmiError("invitation: fp is not a hex SHA-256")
    return Invitation(f"https://{url.netloc.split('@')[-1]}", token, code, fp and fp.lower())


def tls_for(inv: Invitation, cafile: str | None = None):
    """What aiohttp's ssl= takes: a pinned fingerprint, a CA file, or the system's CAs."""
    if inv.fingerprint:
        return aiohttp.Fingerprint(bytes.fromhex(inv.fingerprint))
    return ssl.create_default_context(cafile=cafile)


async def redeem(inv: Invitation, tls) -> Invitation:
    """Trade a short code for a patient token."""
    if inv.token:
        return inv
    async with aiohttp.ClientSession() as http:
        async with http.post(f"{inv.base_url}/api/redeem", json={"code": inv.code}, ssl=tls) as r:
            if r.status != 200:
                raise VrmiError(f"code {inv.code}: refused by the server ({r.status})")
            token = (await r.json())["token"]
    return Invitation(inv.base_url, token, None, inv.fingerprint)


class Refused(VrmiError):
    """The server turned the token away (401/403): retrying cannot help."""


class BlobRefused(VrmiError):
    """The relay would not take a blob (it has no memory left for it); the stream goes on."""


class WSLink:
    """A WebSocket over TLS: everything reliable and in order, poses too."""

    def __init__(self, http: aiohttp.ClientSession, ws: aiohttp.ClientWebSocketResponse):
        self._http, self._ws = http, ws

    @classmethod
    async def open(cls, inv: Invitation, tls) -> WSLink:
        http = aiohttp.ClientSession()
        try:
            ws = await http.ws_connect(f"{inv.base_url}/ws/patient", protocols=("vrmi.1",),
                                       headers={"Authorization": f"Bearer {inv.token}"},
                                       ssl=tls, heartbeat=15, max_msg_size=wire.MAX_MESSAGE + 1)
        except aiohttp.WSServerHandshakeError as e:
            await http.close()
            if e.status in (401, 403):
                raise Refused(f"server refused the invitation ({e.status})") from None
            raise
        except BaseException:
            await http.close()
            raise
        return cls(http, ws)

    async def send(self, data: bytes) -> None:
        await self._ws.send_bytes(data)

    send_pose = send

    async def recv(self) -> bytes | None:
        msg = await self._ws.receive()
        if msg.type == aiohttp.WSMsgType.BINARY:
            return msg.data
        if msg.type == aiohttp.WSMsgType.CLOSE and msg.data in (4403, 4409):
            raise Refused(f"server closed the uplink: {msg.extra or msg.data}")
        return None

    async def close(self) -> None:
        await self._ws.close()
        await self._http.close()


class Publisher:
    """One patient's stream; run() connects and reconnects until stop() is called."""

    def __init__(self, inv: Invitation, tls, transport: str = "wss",
                 on_event=lambda name, **fields: None) -> None:
        if transport not in ("wss", "quic"):
            raise VrmiError(f"transport {transport!r}: wss or quic")
        self.inv, self.tls, self.transport, self.on_event = inv, tls, transport, on_event
        self.hello: bytes | None = None
        self.offset_us = 0  # server clock minus ours
        self.rtt_us: float | None = None
        self.stats: Counter = Counter()
        self.connected = asyncio.Event()
        self._samples: deque[tuple[int, int]] = deque(maxlen=8)  # (rtt, offset)
        self._pose: bytes | None = None
        self._blobs: dict[str, bytes] = {}  # name -> data, until the server has stored it
        self._chunks: deque[tuple[str, bytes]] = deque()  # (blob name, chunk message)
        self._work = asyncio.Event()
        self._stored: dict[str, asyncio.Future] = {}
        self._to_offer: set[str] = set()
        self._stop = asyncio.Event()

    # --- what the pipeline calls -------------------------------------------------------

    def clock_us(self) -> int:
        """Now on the server's clock (our wall clock until the first pong)."""
        return time.time_ns() // 1000 + self.offset_us

    def set_stream(self, stream: dict) -> None:
        self.hello = wire.encode_control({"kind": "hello", "stream": stream})
        self._work.set()

    def publish_pose(self, pose: wire.WirePose) -> None:
        if self._pose is not None:
            self.stats["poses_replaced"] += 1
        self._pose = wire.encode_pose(pose)
        self._work.set()

    def publish_blob(self, name: str, data: bytes) -> asyncio.Future:
        """Send a blob whole (resuming after breaks) -> a future done once it is stored, or
        failed with BlobRefused. A newer blob of the same name replaces one still being sent:
        its queued chunks are dropped and its future cancelled. Call on the event loop."""
        self._chunks = deque(c for c in self._chunks if c[0] != name)
        self._blobs[name] = data
        if name in self._stored:
            self._stored[name].cancel()
        done = self._stored[name] = asyncio.get_running_loop().create_future()
        # A refusal is also told as an event: no "exception never retrieved" when nobody awaits.
        done.add_done_callback(lambda f: f.cancelled() or f.exception())
        self._to_offer.add(name)
        self._work.set()
        return done

    def stop(self) -> None:
        self._stop.set()
        self._work.set()

    # --- connection loop ---------------------------------------------------------------

    async def _open(self):
        if self.transport == "quic":
            from vrmi.streaming.quic import QuicLink

            return await QuicLink.open(self.inv, self.tls)
        return await WSLink.open(self.inv, self.tls)

    async def run(self) -> None:
        """Raises Refused when the server turns the token away; other failures retry."""
        delay = 0.2
        while not self._stop.is_set():
            try:
                link = await self._open()
            except Refused:
                raise
            except (TimeoutError, OSError, aiohttp.ClientError, ConnectionError) as e:
                self.on_event("connect_failed", error=e.__class__.__name__, retry_s=delay)
                await self._sleep(delay)
                delay = min(delay * 2, 5.0)
                continue
            self.stats["connections"] += 1
            self.on_event("connected", transport=self.transport)
            began = time.monotonic()
            try:
                await self._session(link)
            except (TimeoutError, OSError, aiohttp.ClientError, ConnectionError, wire.WireError) as e:
                self.on_event("disconnected", error=e.__class__.__name__)
            finally:
                self.connected.clear()
                await link.close()
            # A link that dies at once (a server refusing something) must not spin.
            delay = 0.2 if time.monotonic() - began > 5 else min(delay * 2, 5.0)
            if not self._stop.is_set():
                await self._sleep(delay / 2)

    async def _sleep(self, seconds: float) -> None:
        try:
            await asyncio.wait_for(self._stop.wait(), seconds)
        except TimeoutError:
            pass

    async def _session(self, link) -> None:
        self._chunks.clear()
        if self.hello:
            await link.send(self.hello)
        self._to_offer = set(self._blobs)
        sent_hello = self.hello
        self.connected.set()
        self._work.set()
        reader = asyncio.create_task(self._read(link))
        pinger = asyncio.create_task(self._ping(link))
        try:
            while not self._stop.is_set() and not reader.done():
                waiter = asyncio.create_task(self._work.wait())
                await asyncio.wait({waiter, reader}, return_when=asyncio.FIRST_COMPLETED)
                waiter.cancel()
                self._work.clear()
                if self.hello is not sent_hello:
                    sent_hello = self.hello
                    await link.send(self.hello)
                while self._to_offer:
                    name = self._to_offer.pop()
                    if name in self._blobs:
                        await link.send(_offer(name, self._blobs[name]))
                # Poses first; then one chunk, so a long texture never holds a pose back
                # by more than a chunk's time on the wire.
                if self._pose is not None and self.hello is not None:
                    pose, self._pose = self._pose, None
                    await link.send_pose(pose)
                    self.stats["poses_sent"] += 1
                if self._chunks:
                    await link.send(self._chunks.popleft()[1])
                    self.stats["chunks_sent"] += 1
                    self._work.set()
            if reader.done():
                reader.result()  # raises what ended the reader
        finally:
            reader.cancel()
            pinger.cancel()

    async def _ping(self, link) -> None:
        for i in itertools.count():
            await link.send(wire.encode_control({"kind": "ping", "t": time.time_ns() // 1000}))
            await asyncio.sleep(0.1 if i < 8 else 2.0)

    async def _read(self, link) -> None:
        while True:
            data = await link.recv()
            if data is None:
                return
            msg = wire.decode_control(data)
            if msg["kind"] == "pong" and isinstance(msg.get("t"), int):
                t1 = time.time_ns() // 1000
                rtt = t1 - msg["t"]
                self._samples.append((rtt, msg["server_us"] - (msg["t"] + t1) // 2))
                self.rtt_us, self.offset_us = min(self._samples)
            elif msg["kind"] == "need":
                data_ = self._blobs.get(msg["blob"])
                if data_ is not None and hashlib.sha256(data_).hexdigest() == msg["sha256"]:
                    chunks = wire.split_blob(msg["blob"], data_)
                    self._chunks.extend((msg["blob"], chunks[i]) for i in msg["missing"]
                                        if 0 <= i < len(chunks))
                    if not msg["missing"]:
                        self._mark_stored(msg["blob"], msg["sha256"])
                    self._work.set()
            elif msg["kind"] == "stored":
                self._mark_stored(msg["blob"], msg["sha256"])
            elif msg["kind"] == "refused":
                self._mark_stored(msg["blob"], msg["sha256"], refused=str(msg.get("reason")))

    def _mark_stored(self, name: str, digest: str, refused: str | None = None) -> None:
        """The blob being sent as name, if its digest is this one, is done with: stored, or
        refused for the reason given (and not offered again)."""
        data = self._blobs.get(name)
        if data is None or hashlib.sha256(data).hexdigest() != digest:
            return
        del self._blobs[name]
        done = self._stored[name]
        if refused is None:
            self.stats["blobs_stored"] += 1
            self.on_event("blob_stored", blob=name, bytes=len(data))
            if not done.done():
                done.set_result(None)
        else:
            self._chunks = deque(c for c in self._chunks if c[0] != name)
            self.stats["blobs_refused"] += 1
            self.on_event("blob_refused", blob=name, bytes=len(data), reason=refused)
            if not done.done():
                done.set_exception(BlobRefused(f"the {name} ({len(data)} bytes) was refused: "
                                               f"{refused}"))


def _offer(name: str, data: bytes) -> bytes:
    return wire.encode_control({"kind": "offer", "blob": name, "size": len(data),
                                "sha256": hashlib.sha256(data).hexdigest()})


def print_event(prefix: str):
    """An on_event that prints one JSON line per event (no tokens in any)."""
    def emit(name: str, **fields) -> None:
        print(json.dumps({"event": f"{prefix}_{name}", **fields}), flush=True)
    return emit
