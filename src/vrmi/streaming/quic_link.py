"""The patient's QUIC link to the relay (UDP, TLS 1.3 built in): the counterpart of ws_link.

Poses go as DATAGRAM frames, never retransmitted; the token, hello, blob chunks and pings
on one bidirectional stream, length-prefixed (quic_relay.py has the whole exchange).
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import ssl
from typing import Any, cast
from urllib.parse import urlsplit

from aioquic.asyncio import QuicConnectionProtocol, connect
from aioquic.quic.events import ConnectionTerminated, QuicEvent, StreamDataReceived

from vrmi.streaming import wire
from vrmi.streaming.adapters import peer_certificate_der
from vrmi.streaming.errors import Refused
from vrmi.streaming.invitation import Invitation, Tls
from vrmi.streaming.quic_config import configuration


class _ClientProtocol(QuicConnectionProtocol):
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.inbox: asyncio.Queue[bytes | None] = asyncio.Queue()
        self._decoder = wire.StreamDecoder()

    def quic_event_received(self, ev: QuicEvent) -> None:
        if isinstance(ev, StreamDataReceived):
            for m in self._decoder.feed(ev.data):
                self.inbox.put_nowait(m)
        elif isinstance(ev, ConnectionTerminated):
            self.inbox.put_nowait(None)


class QuicLink:
    """The patient's end: the Link interface of ws_link.WSLink, over QUIC."""

    def __init__(self, stack: contextlib.AsyncExitStack, protocol: _ClientProtocol) -> None:
        self._stack, self._p = stack, protocol
        self._stream = protocol.quic_connection.get_next_available_stream_id()

    @classmethod
    async def open(cls, inv: Invitation, tls: Tls) -> QuicLink:
        url = urlsplit(inv.base_url)
        config = configuration(is_client=True)
        config.server_name = url.hostname
        if inv.fingerprint:
            config.verify_mode = ssl.CERT_NONE  # pinned below, after the handshake
        elif isinstance(tls, ssl.SSLContext):
            config.load_verify_locations(cadata=_ca_pem(tls))
        stack = contextlib.AsyncExitStack()
        try:
            protocol = await stack.enter_async_context(connect(
                url.hostname or "", url.port or 443, configuration=config, create_protocol=_ClientProtocol))
            if inv.fingerprint:
                der = peer_certificate_der(protocol)
                if der is None or hashlib.sha256(der).hexdigest() != inv.fingerprint:
                    raise ConnectionError("QUIC: the server's certificate does not match the invitation")
            link = cls(stack, cast(_ClientProtocol, protocol))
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
        self._p.quic_connection.send_stream_data(self._stream, wire.frame_stream(data))
        self._p.transmit()

    async def send_pose(self, data: bytes) -> None:
        self._p.quic_connection.send_datagram_frame(data)
        self._p.transmit()

    async def recv(self) -> bytes | None:
        return await self._p.inbox.get()

    async def close(self) -> None:
        await self._stack.aclose()


def _ca_pem(ctx: ssl.SSLContext) -> bytes | None:
    """The CA certificates an SSLContext trusts, as PEM for aioquic; None for its defaults."""
    ders = ctx.get_ca_certs(binary_form=True)
    return "".join(ssl.DER_cert_to_PEM_cert(der) for der in ders).encode() if ders else None
