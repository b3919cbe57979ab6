"""The QUIC settings the relay and the patient's link share."""

from __future__ import annotations

from aioquic.quic.configuration import QuicConfiguration

from vrmi.streaming import wire
from vrmi.streaming.limits import QUIC_IDLE_TIMEOUT_S

ALPN = "vrmi/1"


def configuration(is_client: bool) -> QuicConfiguration:
    """vrmi's ALPN and idle timeout, and datagrams as large as any message."""
    return QuicConfiguration(is_client=is_client, alpn_protocols=[ALPN], idle_timeout=QUIC_IDLE_TIMEOUT_S,
                             max_datagram_frame_size=wire.MAX_MESSAGE)
