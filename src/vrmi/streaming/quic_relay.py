"""The relay's QUIC side (aioquic, TLS 1.3 built in), beside the WSS server on its port number.

Pose frames go as QUIC DATAGRAM frames (RFC 9221): unreliable and never
retransmitted, so a lost pose costs nothing but itself and never holds the
next one back, as a WebSocket's TCP must. Everything else (the token, the
hello, blob chunks, pings) goes on one bidirectional stream, reliable and in
order, each message length-prefixed (wire.frame_stream). The first stream
message must be {"kind": "auth", "token": ...}; the server answers
{"kind": "welcome"}, or {"kind": "error", "status": 401|403} and closes.

Before any of it, a client's address is validated (a Retry packet, so a spoofed source
cannot make the relay hold connections or reflect its handshake), the connection passes the
relay's QUIC gate (limits.Limits.quic_max_connections, and per address), and its auth must
come within limits.Limits.auth_timeout_s. Closing codes are 0x1000 + an HTTP status, except
the gate's refusal during the handshake: QUIC's CONNECTION_REFUSED with the reason.
"""

from __future__ import annotations

import asyncio
import functools
from typing import Any

from aioquic.asyncio import QuicConnectionProtocol, serve
from aioquic.asyncio.server import QuicServer
from aioquic.quic.events import ConnectionTerminated, DatagramFrameReceived, QuicEvent, StreamDataReceived
from aioquic.quic.packet import QuicErrorCode

from vrmi.streaming import wire
from vrmi.streaming.errors import AuthError, WireError
from vrmi.streaming.guard import Gate, Rate
from vrmi.streaming.log import event
from vrmi.streaming.quic_config import configuration
from vrmi.streaming.rooms import PATIENT, Room
from vrmi.streaming.server import RelayServer


class _Patient:
    """What a Room holds as its publisher: something it can close."""

    def __init__(self, protocol: _ServerProtocol) -> None:
        self._protocol = protocol

    async def close(self, *, code: int = 0, message: bytes = b"") -> None:
        self._protocol.close(error_code=code, reason_phrase=message.decode(errors="replace"))


class _ServerProtocol(QuicConnectionProtocol):
    def __init__(self, *args: Any, relay: RelayServer, gate: Gate, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.relay, self.patient, self._gate = relay, _Patient(self), gate
        self.room: Room | None = None
        self._stream: int | None = None
        self._decoder = wire.StreamDecoder()
        self._address: str | None = None  # once it is through the gate
        self._rate = Rate(relay.limits.patient_messages_per_s, relay.limits.patient_burst)
        self._auth_deadline: asyncio.TimerHandle | None = None
        self._gated = False

    def datagram_received(self, data: bytes | str, addr: Any) -> None:
        super().datagram_received(data, addr)
        if not self._gated:
            self._gated = True
            self._admit(str(addr[0]))

    def _admit(self, address: str) -> None:
        """At the first datagram: by now its address is validated (Retry) and its Initial
        processed, so a refusal reaches the client."""
        refusal = self._gate.admit(address)
        if refusal is not None:
            # Mid-handshake an application's code would reach the client as APPLICATION_ERROR:
            # QUIC's own refusal says it plainly, with the reason.
            self._quic.close(error_code=QuicErrorCode.CONNECTION_REFUSED, frame_type=0,
                             reason_phrase=refusal[1])
            self.transmit()
            return
        self._address = address
        self._auth_deadline = asyncio.get_running_loop().call_later(
            self.relay.limits.auth_timeout_s, self._no_auth)

    def _no_auth(self) -> None:
        if self.room is None:
            event("auth_denied", route="quic", status=408, reason="no auth in time")
            self.close(error_code=0x1000 + 408, reason_phrase="authenticate first")

    def quic_event_received(self, ev: QuicEvent) -> None:
        if isinstance(ev, ConnectionTerminated):
            if self._auth_deadline is not None:
                self._auth_deadline.cancel()
            if self._address is not None:
                self._gate.release(self._address)
                self._address = None
        if isinstance(ev, StreamDataReceived):
            if self._stream is None:
                self._stream = ev.stream_id
            if ev.stream_id != self._stream:
                return
            try:
                messages = self._decoder.feed(ev.data)
            except WireError as e:
                self._reject(e)
                self.close(error_code=0x1009 if self.room else 0x1401, reason_phrase="oversized message")
                return
            for m in messages:
                if not self._rate.allow():  # a reliable stream cannot drop one: refused whole
                    self._reject(WireError("message: past the connection's message rate"))
                    self.close(error_code=0x1000 + 429, reason_phrase="too many messages")
                    return
                self._message(m)
        elif isinstance(ev, DatagramFrameReceived):
            if self.room is None:
                return
            if not self._rate.allow():  # poses are latest-wins: an excess one is dropped
                self._reject(WireError("message: past the connection's message rate"))
            elif ev.data[1:2] != bytes([wire.POSE]):
                self._reject(WireError("message: only pose frames go as datagrams"))
                return
            self.room.on_patient_message(ev.data)
        elif isinstance(ev, ConnectionTerminated) and self.room is not None:
            self.room.connections.pop(self.patient, None)
            self.room.detach_patient(self.patient)
            event("patient_disconnected", room=self.room.id, transport="quic")
            self.room = None

    def _reject(self, e: WireError) -> None:
        self.relay.counters["rejected"] += 1
        if self.room is not None:
            self.room.reject(e)

    def _message(self, data: bytes) -> None:
        if self.room is not None:
            for reply in self.room.on_patient_message(data):
                self.send(reply)
            return
        try:
            msg = wire.decode_control(data)
            if msg["kind"] != "auth":
                raise AuthError(401, "authenticate first")
            token = msg.get("token") if isinstance(msg.get("token"), str) else None
            room = self.relay.registry.authorize(token, PATIENT)
        except (WireError, AuthError) as e:
            status = e.status if isinstance(e, AuthError) else 401
            event("auth_denied", route="quic", status=status, reason=str(e))
            self.send(wire.encode_control({"kind": "error", "status": status}))
            self.close(error_code=0x1000 + status, reason_phrase="refused")
            return
        self.room = room
        room.connections[self.patient] = (token, PATIENT)
        old = room.attach_patient(self.patient)
        if old is not None:
            asyncio.ensure_future(old.close(code=4409, message=b"replaced by a newer connection"))
        self.relay.counters["connections"] += 1
        event("patient_connected", room=room.id, transport="quic")
        self.send(wire.encode_control({"kind": "welcome"}))

    def send(self, data: bytes) -> None:
        """One message on the patient's stream (the stream it opened with its first)."""
        if self._stream is not None:
            self.quic_connection.send_stream_data(self._stream, wire.frame_stream(data))
            self.transmit()


class QuicRelay:
    """QUIC on the relay's port number (UDP), same certificate, same rooms."""

    def __init__(self, relay: RelayServer) -> None:
        self.relay = relay
        limits = relay.limits
        self.gate = Gate(limits.quic_max_connections, limits.max_connections_per_address, relay.trusted)
        self._server: QuicServer | None = None

    async def start(self) -> None:
        config = configuration(is_client=False)
        config.load_cert_chain(str(self.relay.cert), str(self.relay.key))
        self._server = await serve(self.relay.host, self.relay.port, configuration=config, retry=True,
                                   create_protocol=functools.partial(_ServerProtocol, relay=self.relay,
                                                                     gate=self.gate))
        event("quic_started", host=self.relay.host, port=self.relay.port)

    def stop(self) -> None:
        if self._server is not None:
            self._server.close()
