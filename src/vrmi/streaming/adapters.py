"""What the patient's link reads of aioquic's state beyond sent and received data, in one place.

The certificate a QUIC peer presented (for pinning; aioquic keeps it on its TLS context, which
its reference does not document). test_streaming_server.py calls it on real sockets, so an
upgrade that moves it fails there, by name.
"""

from __future__ import annotations

from aioquic.asyncio import QuicConnectionProtocol
from cryptography.hazmat.primitives.serialization import Encoding


def peer_certificate_der(protocol: QuicConnectionProtocol) -> bytes | None:
    """The certificate the QUIC peer presented, DER, after the handshake; None without one."""
    certificates = protocol.quic_connection.tls.peer_certificates
    return certificates[0].public_bytes(Encoding.DER) if certificates else None
