"""What the relay lets each client do: how many connections at once (in all, and per address),
how fast it may send (message and request rates), and which address it is (the peer's, or
behind a trusted reverse proxy the one the proxy forwards). The numbers are limits.Limits.
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Mapping
from http import HTTPStatus
from typing import cast

from vrmi.streaming.limits import Limits


class WrongGuesses:
    """Wrong codes in the last minute, per client address (so that one client cannot lock out
    the others) and from all together (a cap on a distributed guess)."""

    def __init__(self, per_client: int, total: int) -> None:
        self.per_client, self.total = per_client, total
        self._all: deque[float] = deque()
        self._clients: dict[str, deque[float]] = {}

    def forget_old(self, now: float) -> None:
        while self._all and self._all[0] < now - 60:
            self._all.popleft()
        for client, failures in list(self._clients.items()):
            while failures and failures[0] < now - 60:
                failures.popleft()
            if not failures:
                del self._clients[client]

    def blocked(self, client: str | None) -> bool:
        self.forget_old(time.time())
        return (len(self._clients.get(str(client), ())) >= self.per_client
                or len(self._all) >= self.total)

    def failed(self, client: str | None) -> None:
        now = time.time()
        self._all.append(now)
        self._clients.setdefault(str(client), deque()).append(now)


class Rate:
    """A token bucket: per_s messages a second on average, burst at once."""

    def __init__(self, per_s: float, burst: int) -> None:
        self.per_s, self.burst = per_s, burst
        self._tokens, self._last = float(burst), time.monotonic()

    def _refill(self) -> None:
        now = time.monotonic()
        self._tokens = min(self.burst, self._tokens + (now - self._last) * self.per_s)
        self._last = now

    def allow(self) -> bool:
        """Take one if there is one (a refused message costs nothing)."""
        self._refill()
        if self._tokens < 1:
            return False
        self._tokens -= 1
        return True

    async def wait(self) -> None:
        """Take one, sleeping until it is due: a reader that waits here stops reading its
        socket, and TCP slows the sender down to the rate. It yields even when one is there,
        so a burst already buffered cannot run ahead of the doctors' senders (their outboxes
        would look slow) or of other connections."""
        self._refill()
        self._tokens -= 1
        await asyncio.sleep(max(0.0, -self._tokens / self.per_s))


class TrustedProxies:
    """The reverse proxies (addresses or networks) whose forwarding headers are believed."""

    def __init__(self, proxies: Iterable[str] = ()) -> None:
        self._networks = [ipaddress.ip_network(p.strip(), strict=False) for p in proxies]

    def __contains__(self, address: object) -> bool:
        try:
            ip = ipaddress.ip_address(str(address))
        except ValueError:
            return False
        return any(ip in n for n in self._networks)

    def client(self, peer: str | None, headers: Mapping[str, str]) -> str | None:
        """The client's address: the peer's, unless the peer is a trusted proxy; then the
        nearest hop in its forwarding header that is not one itself (each proxy appends the
        address it saw, so the hops left of that one are the client's to forge)."""
        if peer not in self:
            return peer
        hops = _forwarded_for(headers)
        return next((h for h in reversed(hops) if h not in self), hops[0] if hops else peer)


def _forwarded_for(headers: Mapping[str, str]) -> list[str]:
    """The hops of RFC 7239's Forwarded (its for= values), else of X-Forwarded-For, first first."""
    forwarded = headers.get("Forwarded")
    if forwarded is None:
        return [h.strip() for h in headers.get("X-Forwarded-For", "").split(",") if h.strip()]
    hops = []
    for element in forwarded.split(","):
        for pair in element.split(";"):
            key, _, value = pair.strip().partition("=")
            if key.lower() == "for":
                hops.append(_strip_port(value.strip().strip('"')))
    return hops


def _strip_port(node: str) -> str:
    if node.startswith("["):  # "[2001:db8::1]:4711"
        return node[1:].partition("]")[0]
    return node.partition(":")[0] if node.count(":") == 1 else node


class Gate:
    """Connections open at once, in all and per client address; a trusted proxy's are counted
    only in all (it carries many clients)."""

    def __init__(self, total: int, per_address: int, exempt: TrustedProxies) -> None:
        self.total, self.per_address, self._exempt = total, per_address, exempt
        self.open: Counter[str] = Counter()
        self.held = 0
        self.refused = 0

    def admit(self, address: str) -> tuple[int, str] | None:
        """Count a new connection in -> None, or the HTTP status and reason it is refused with
        (it is not counted)."""
        refusal = None
        if self.held >= self.total:
            refusal = 503, "the relay has as many connections as it takes; try again later"
        elif self.open[address] >= self.per_address and address not in self._exempt:
            refusal = 429, "too many connections from this address"
        if refusal is not None:
            self.refused += 1
            return refusal
        self.held += 1
        self.open[address] += 1
        return None

    def release(self, address: str) -> None:
        self.held -= 1
        self.open[address] -= 1
        if not self.open[address]:
            del self.open[address]


class HttpGate:
    """The TCP listener's protocol factory: each connection through the gate (refused with a
    one-line 503 or 429 when over a cap) to aiohttp's protocol, with its request rate."""

    def __init__(self, factory: Callable[[], asyncio.Protocol], gate: Gate, limits: Limits) -> None:
        self._factory, self.gate, self.limits = factory, gate, limits
        self.rates: dict[asyncio.BaseTransport, Rate] = {}  # per open connection

    def __call__(self) -> asyncio.Protocol:
        return _Guarded(self)

    def rate(self, transport: asyncio.BaseTransport | None) -> Rate | None:
        """The request rate of the connection a request came on."""
        return self.rates.get(transport) if transport is not None else None


class _Guarded(asyncio.Protocol):
    """aiohttp's protocol for one connection, behind the gate; everything else passes through."""

    def __init__(self, owner: HttpGate) -> None:
        self._owner = owner
        self._inner: asyncio.Protocol | None = None
        self._address = ""
        self._transport: asyncio.BaseTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        peer = transport.get_extra_info("peername")
        self._address = str(peer[0]) if peer else ""
        refusal = self._owner.gate.admit(self._address)
        if refusal is not None:
            status, reason = refusal
            body = json.dumps({"error": reason}).encode() + b"\n"
            head = (f"HTTP/1.1 {status} {HTTPStatus(status).phrase}\r\nContent-Type: application/json\r\n"
                    f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n")
            cast(asyncio.Transport, transport).write(head.encode() + body)
            transport.close()
            return
        limits = self._owner.limits
        self._transport = transport
        self._owner.rates[transport] = Rate(limits.http_requests_per_s, limits.http_burst)
        self._inner = self._owner._factory()
        self._inner.connection_made(transport)

    def connection_lost(self, exc: Exception | None) -> None:
        if self._inner is None:
            return
        self._owner.gate.release(self._address)
        self._owner.rates.pop(self._transport, None)  # type: ignore[arg-type]
        self._inner.connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        if self._inner is not None:
            self._inner.data_received(data)

    def eof_received(self) -> bool | None:
        return self._inner.eof_received() if self._inner is not None else None

    def pause_writing(self) -> None:
        if self._inner is not None:
            self._inner.pause_writing()

    def resume_writing(self) -> None:
        if self._inner is not None:
            self._inner.resume_writing()

