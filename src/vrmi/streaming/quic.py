"""The UDP uplink: QUIC (aioquic, TLS 1.3 built in) beside the WSS server.

Pose frames go as QUIC DATAGRAM frames (RFC 9221): unreliable and never
retransmitted, so a lost pose costs nothing but itself and never holds the
next one back, as a WebSocket's TCP must. Everything else (the token, the
hello, blob chunks, pings) goes on one bidirectional stream, reliable and in
order, each message length-prefixed (wire.frame_stream). The first stream
message must be {"kind": "auth", "token": ...}; the server answers
{"kind": "welcome"}, or {"kind": "error", "status": 401|403} and closes.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import ssl
from urllib.parse import urlsplit

from aioquic.asyncio import QuicConnectionProtocol, connect, serve
from aioquic.quic.configuration import QuicConfiguration
from aioquic.quic.events import ConnectionTerminated, DatagramFrameReceived, StreamDataReceived

from vrmi.streaming import wire
from vrmi.streaming.log import event
from vrmi.streaming.rooms import PATIENT, AuthError
from vrmi.streaming.server import RelayServer

ALPN = "vrmi/1"
IDLE_TIMEOUT_S = 6.0  # a vanished patient is noticed this soon (pings come every 2 s)


def _configuration(is_client: bool) -> QuicConfiguration:
    return QuicConfiguration(is_client=is_client, alpn_protocols=[ALPN], idle_timeout=IDLE_TIMEOUT_S,
                             max_datagram_frame_size=wire.MAX_MESSAGE)


class _Patient:
    """What a Room holds as its publisher: something it can close."""

    def __init__(self, protocol: _ServerProtocol) -> None:
        self._protocol = protocol

    async def close(self, code: int = 0, message: bytes = b"") -> None:
        self._protocol.end(code, message.decode(errors="replace"))


class _ServerProtocol(QuicConnectionProtocol):
    def __init__(self, *args, relay: RelayServer, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.relay, self.room, self.patient = relay, None, _Patient(self)
        self._stream: int | None = None
        self._decoder = wire.StreamDecoder()

    def quic_event_received(self, ev) -> None:
        if isinstance(ev, StreamDataReceived):
            if self._stream is None:
                self._stream = ev.stream_id
            if ev.stream_id != self._stream:
                return
            try:
                messages = self._decoder.feed(ev.data)
            except wire.WireError as e:
                self._reject(e)
                self.end(0x1009 if self.room else 0x1401, "oversized message")
                return
            for m in messages:
                self._message(m)
        elif isinstance(ev, DatagramFrameReceived):
            if self.room is None:
                return
            if ev.data[1:2] != bytes([wire.POSE]):
                self._reject(wire.WireError("message: only pose frames go as datagrams"))
                return
            self.room.on_patient_message(ev.data)
        elif isinstance(ev, ConnectionTerminated) and self.room is not None:
            self.room.connections.pop(self.patient, None)
            self.room.detach_patient(self.patient)
            event("patient_disconnected", room=self.room.id, transport="quic")
            self.room = None

    def _reject(self, e: wire.WireError) -> None:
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
        except (wire.WireError, AuthError) as e:
            status = e.status if isinstance(e, AuthError) else 401
            event("auth_denied", route="quic", status=status, reason=str(e))
            self.send(wire.encode_control({"kind": "error", "status": status}))
            self.end(0x1000 + status, "refused")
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
        self._quic.send_stream_data(self._stream, wire.frame_stream(data))
        self.transmit()

    def end(self, code: int, reason: str) -> None:
        self._quic.close(error_code=code, reason_phrase=reason)
        self.transmit()


class QuicRelay:
    """QUIC on the relay's port number (UDP), same certificate, same rooms."""

    def __init__(self, relay: RelayServer) -> None:
        self.relay = relay
        self._server = None

    async def start(self) -> None:
        config = _configuration(is_client=False)
        config.load_cert_chain(str(self.relay.cert), str(self.relay.key))
        self._server = await serve(self.relay.host, self.relay.port, configuration=config,
                                   create_protocol=lambda *a, **k: _ServerProtocol(*a, relay=self.relay, **k))
        event("quic_started", host=self.relay.host, port=self.relay.port)

    def stop(self) -> None:
        if self._server is not None:
            self._server.close()


class _ClientProtocol(QuicConnectionProtocol):
    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.inbox: asyncio.Queue[bytes | None] = asyncio.Queue()
        self._decoder = wire.StreamDecoder()

    def quic_event_received(self, ev) -> None:
        if isinstance(ev, StreamDataReceived):
            for m in self._decoder.feed(ev.data):
                self.inbox.put_nowait(m)
        elif isinstance(ev, ConnectionTerminated):
            self.inbox.put_nowait(None)


class QuicLink:
    """The patient's end: the Link interface of uplink.WSLink, over QUIC."""

    def __init__(self, stack: contextlib.AsyncExitStack, protocol: _ClientProtocol) -> None:
        self._stack, self._p = stack, protocol
        self._stream = protocol._quic.get_next_available_stream_id()

    @classmethod
    async def open(cls, inv, tls) -> QuicLink:
        from vrmi.streaming.uplink import Refused

        url = urlsplit(inv.base_url)
        config = _configuration(is_client=True)
        config.server_name = url.hostname
        if inv.fingerprint:
            config.verify_mode = ssl.CERT_NONE  # pinned below, after the handshake
        elif isinstance(tls, ssl.SSLContext):
            config.load_verify_locations(cadata=_ca_pem(tls) or None)
        stack = contextlib.AsyncExitStack()
        try:
            protocol = await stack.enter_async_context(connect(
                url.hostname, url.port or 443, configuration=config, create_protocol=_ClientProtocol))
            if inv.fingerprint:
                cert = protocol._quic.tls._peer_certificate
                from cryptography.hazmat.primitives.serialization import Encoding

                if cert is None or hashlib.sha256(cert.public_bytes(Encoding.DER)).hexdigest() != inv.fingerprint:
                    raise ConnectionError("QUIC: the server's certificate does not match the invitation")
            link = cls(stack, protocol)
            await link.send(wire.encode_control({"kind": "auth", "token": inv.token}))
            reply = await asyncio.wait_for(link.recv(), 5)
            msg = wire.decode_control(reply) if reply else {"kind": "error", "status": 0}
            if msg["kind"] != "welcome":
                raise Refused(f"server refused the invitation ({msg.get('status')})")
            return link
        except BaseException:
            await stack.aclose()
            raise

    async def send(self, data: bytes) -> None:
        self._p._quic.send_stream_data(self._stream, wire.frame_stream(data))
        self._p.transmit()

    async def send_pose(self, data: bytes) -> None:
        self._p._quic.send_datagram_frame(data)
        self._p.transmit()

    async def recv(self) -> bytes | None:
        return await self._p.inbox.get()

    async def close(self) -> None:
        await self._stack.aclose()


def _ca_pem(ctx: ssl.SSLContext) -> str:
    """The CA certificates an SSLContext trusts, as PEM, for aioquic."""
    return "".join(ssl.DER_cert_to_PEM_cert(der) for der in ctx.get_ca_certs(binary_form=True))
