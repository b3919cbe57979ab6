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
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import Any, Protocol

import aiohttp

from vrmi.errors import VrmiError
from vrmi.streaming import wire
from vrmi.streaming.errors import BlobRefused, Refused, WireError
from vrmi.streaming.invitation import Invitation, Tls
from vrmi.streaming.quic_link import QuicLink
from vrmi.streaming.ws_link import WSLink

# on_event(name, **fields): what the Publisher tells its caller (connections, blobs stored).
EventSink = Callable[..., None]


class Link(Protocol):
    """A connection to the relay: ws_link.WSLink or quic_link.QuicLink."""

    async def send(self, data: bytes) -> None: ...

    async def send_pose(self, data: bytes) -> None: ...

    async def recv(self) -> bytes | None: ...

    async def close(self) -> None: ...


class Publisher:
    """One patient's stream; run() connects and reconnects until stop() is called."""

    def __init__(self, inv: Invitation, tls: Tls, transport: str = "wss",
                 on_event: EventSink = lambda name, **fields: None) -> None:
        if transport not in ("wss", "quic"):
            raise VrmiError(f"transport {transport!r}: wss or quic")
        self.inv, self.tls, self.transport, self.on_event = inv, tls, transport, on_event
        self.hello: bytes | None = None
        self.offset_us = 0  # server clock minus ours
        self.rtt_us: float | None = None
        self.stats: Counter[str] = Counter()
        self.connected = asyncio.Event()
        self._samples: deque[tuple[int, int]] = deque(maxlen=8)  # (rtt, offset)
        self._pose: bytes | None = None
        self._blobs: dict[str, bytes] = {}  # name -> data, until the server has stored it
        self._chunks: deque[tuple[str, bytes]] = deque()  # (blob name, chunk message)
        self._work = asyncio.Event()
        self._stored: dict[str, asyncio.Future[None]] = {}
        self._to_offer: set[str] = set()
        self._stop = asyncio.Event()

    # --- what the pipeline calls -------------------------------------------------------

    def clock_us(self) -> int:
        """Now on the server's clock (our wall clock until the first pong)."""
        return time.time_ns() // 1000 + self.offset_us

    def set_stream(self, stream: dict[str, Any]) -> None:
        self.hello = wire.encode_control({"kind": "hello", "stream": stream})
        self._work.set()

    def publish_pose(self, pose: wire.WirePose) -> None:
        if self._pose is not None:
            self.stats["poses_replaced"] += 1
        self._pose = wire.encode_pose(pose)
        self._work.set()

    def publish_blob(self, name: str, data: bytes) -> asyncio.Future[None]:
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

    async def _open(self) -> Link:
        if self.transport == "quic":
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
            except (TimeoutError, OSError, aiohttp.ClientError, ConnectionError, WireError) as e:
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

    async def _session(self, link: Link) -> None:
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
                if self.hello is not None and self.hello is not sent_hello:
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

    async def _ping(self, link: Link) -> None:
        for i in itertools.count():
            await link.send(wire.encode_control({"kind": "ping", "t": time.time_ns() // 1000}))
            await asyncio.sleep(0.1 if i < 8 else 2.0)

    async def _read(self, link: Link) -> None:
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


def print_event(prefix: str) -> EventSink:
    """An on_event that prints one JSON line per event (no tokens in any)."""
    def emit(name: str, **fields: Any) -> None:
        print(json.dumps({"event": f"{prefix}_{name}", **fields}), flush=True)
    return emit
