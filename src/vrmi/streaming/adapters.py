"""What the relay and the patient's link read of aiohttp's and aioquic's state, in one place.

Neither is sent or received data: the port a listening site got, and the certificate a QUIC
peer presented (for pinning; aioquic keeps it on its TLS context, which its reference does not
document). test_streaming_server.py calls both on real sockets, so an upgrade that moves one
fails there, by name.
"""

from __future__ import annotations

from aiohttp import web
from aioquic.asyncio import QuicConnectionProtocol
from cryptography.hazmat.primitives.serialization import Encoding


def listening_port(runner: web.AppRunner) -> int:
    """The TCP port the runner's first site listens on (the one the system chose for port 0)."""
    return int(runner.addresses[0][1])


def peer_certificate_der(protocol: QuicConnectionProtocol) -> bytes | None:
    """The certificate the QUIC peer presented, DER, after the handshake; None without one."""
    certificates = protocol.quic_connection.tls.peer_certificates
    return certificates[0].public_bytes(Encoding.DER) if certificates else None
