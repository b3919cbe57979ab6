"""Live frames and notices between server instances: the message broker.

Several `vrmi serve` instances behind a load balancer may hold the same room: the patient on
one, doctors on others. What a room sends its doctors crosses to the others through a broker
(fanout.py says what crosses); one `vrmi serve` alone needs none (LocalBroker).

Why NATS and not Redis pub/sub: what crosses is live pose frames and a room's notices, where
a frame late is a frame lost, so at-most-once fan-out with nothing persisted is exactly what
is needed, and NATS core does only that (Redis brings a store we would not use and must
then be kept from filling); a subject per room and kind (`vrmi.room.<id>.<kind>`) with
wildcard subscriptions keeps each room's messages in the order they were published across
kinds; the server is one static binary (Debian's nats-server) with no configuration to
keep; and nats-py is asyncio-native, on the relay's own event loop, reconnecting by itself
and subscribing again after a reconnection.

While the broker is unreachable, publish drops (counted in .dropped) rather than buffering:
poses replayed late are of no use, and the state a room shows is published again by the
fanout's heartbeat once the broker is back. Nothing on the broker is personal beyond what
the relay's doctors receive; room ids only in the log.
"""

from __future__ import annotations

import asyncio
import logging
import re
import secrets
from collections.abc import Callable
from typing import Protocol
from urllib.parse import urlsplit

from nats.aio.client import Client
from nats.aio.msg import Msg
from nats.errors import Error as NatsError

from vrmi.errors import VrmiError
from vrmi.streaming.log import event

PREFIX = "vrmi.room"
ORIGIN = "Vrmi-Origin"  # the header naming the instance that published a message
_TOKEN = re.compile(r"[A-Za-z0-9_-]{1,128}")

# handler(kind, origin, payload): origin is the publishing instance's id.
Handler = Callable[[str, str, bytes], None]


class Subscription(Protocol):
    async def unsubscribe(self) -> None: ...


class Broker(Protocol):
    """Carries a room's messages to the same room on the other instances (never back to the
    instance that published them)."""

    async def publish(self, room_id: str, kind: str, payload: bytes) -> None: ...

    async def subscribe(self, room_id: str, handler: Handler) -> Subscription: ...

    async def close(self) -> None: ...


class _NoSubscription:
    async def unsubscribe(self) -> None:
        return None


class LocalBroker:
    """The embedded default, one instance alone: nothing crosses, no broker to run."""

    async def publish(self, room_id: str, kind: str, payload: bytes) -> None:
        return None

    async def subscribe(self, room_id: str, handler: Handler) -> Subscription:
        return _NoSubscription()

    async def close(self) -> None:
        return None


def subject(room_id: str, kind: str) -> str:
    """`vrmi.room.<id>.<kind>`; VrmiError for a name a NATS subject cannot hold as one token."""
    for what, name in (("room id", room_id), ("message kind", kind)):
        if name != "*" and not _TOKEN.fullmatch(name):
            raise VrmiError(f"{what} {name!r}: a broker subject takes 1 to 128 letters, digits, "
                            "_ or - here")
    return f"{PREFIX}.{room_id}.{kind}"


def redacted(url: str) -> str:
    """The URL without its user and password, for messages and the log."""
    parts = urlsplit(url)
    host = parts.hostname or ""
    return parts._replace(netloc=host if parts.port is None else f"{host}:{parts.port}").geturl()


class NatsBroker:
    """A NATS connection shared by all rooms of this instance (NatsBroker.connect)."""

    def __init__(self, instance_id: str, where: str) -> None:
        self._nc, self.instance_id, self._where = Client(), instance_id, where
        self.dropped = 0  # messages not published while the broker was unreachable
        self.received = 0  # messages of the rooms subscribed to, our own echoes included

    @classmethod
    async def connect(cls, url: str, instance_id: str | None = None,
                      reconnect_wait_s: int = 1, timeout_s: float = 5.0) -> NatsBroker:
        """url: nats://host:port (user:password@ if the server asks); instance_id: this
        instance's name on the broker, random by default; reconnect_wait_s: seconds between
        tries to reach a broker that went away (tried for ever once connected). VrmiError if
        it cannot be reached within timeout_s now."""
        broker = cls(instance_id or secrets.token_hex(8), redacted(url))
        try:
            # Tries for ever (nats-py knows no separate limit for the first connection): the
            # timeout is what fails a start against a broker that is not there.
            async with asyncio.timeout(timeout_s):
                await broker._nc.connect(
                    url, name=f"vrmi-{broker.instance_id}", no_echo=True, allow_reconnect=True,
                    max_reconnect_attempts=-1, reconnect_time_wait=reconnect_wait_s,
                    error_cb=broker._failed, disconnected_cb=broker._disconnected,
                    reconnected_cb=broker._reconnected)
        except (OSError, NatsError, TimeoutError) as e:
            await broker._nc.close()
            cause = f"nothing answered in {timeout_s:g} s" if isinstance(e, TimeoutError) \
                else type(e).__name__
            raise VrmiError(f"the message broker at {broker._where} cannot be reached "
                            f"({cause}); is nats-server running there?") from None
        event("broker_connected", broker=broker._where, instance=broker.instance_id)
        return broker

    async def _disconnected(self) -> None:
        if not self._nc.is_closed:  # our own close() is no news
            event("broker_disconnected", logging.WARNING, broker=self._where)

    async def _reconnected(self) -> None:
        event("broker_reconnected", broker=self._where)

    async def _failed(self, e: Exception) -> None:
        event("broker_error", logging.WARNING, broker=self._where, error=type(e).__name__)

    @property
    def connected(self) -> bool:
        return self._nc.is_connected

    async def publish(self, room_id: str, kind: str, payload: bytes) -> None:
        if not self._nc.is_connected:
            self.dropped += 1
            return
        await self._nc.publish(subject(room_id, kind), payload,
                               headers={ORIGIN: self.instance_id})

    async def subscribe(self, room_id: str, handler: Handler) -> Subscription:
        async def received(msg: Msg) -> None:
            self.received += 1
            origin = (msg.headers or {}).get(ORIGIN, "")
            # no_echo keeps our own messages away already; the tag is what guarantees it.
            if origin and origin != self.instance_id:
                handler(msg.subject.rsplit(".", 1)[1], origin, msg.data)

        return await self._nc.subscribe(subject(room_id, "*"), cb=received)

    async def close(self) -> None:
        await self._nc.close()
