"""Every size, count, rate and timeout the relay enforces, in one place.

docs/limits.md is their table (each with its reason and the test that checks it); the
modules that enforce them import them from here, so the table and the code read the same
numbers. The constants are the protocol's (both ends rely on them); Limits holds what an
operator may tune, with the defaults `vrmi relay` and `vrmi serve` run with.
"""

from __future__ import annotations

from dataclasses import dataclass

# --- Messages (docs/protocol.md) ---------------------------------------------------------
CHUNK_SIZE = 64 * 1024  # a blob chunk's data
MAX_CONTROL = 16 * 1024  # a control message, its two-byte head included
MAX_BLOB = 64 * 1024 * 1024  # a 4k texture PNG is ~20 MB; a session's poses far less
MAX_MESSAGE = CHUNK_SIZE + 80  # the largest message either transport accepts (a whole chunk)
MAX_POSE_JOINTS = 255  # a pose frame counts its rotations in one byte

# --- The patient's hello: small enough that the state message built from it always fits --
MAX_JOINTS = 64  # MANO has 16 joints, Anny's hand fewer than 64
MAX_NAME = 64  # characters in a joint name or a hand model's name
MAX_FPS = 1000.0
# The stream's JSON, at most; the state message adds the patient's status and five blobs'
# digests and sizes (under 600 bytes), so it stays under MAX_CONTROL.
MAX_STREAM_JSON = 12 * 1024

# --- Requests and tokens ------------------------------------------------------------------
MAX_REQUEST_BODY = 64 * 1024  # aiohttp's client_max_size: a redeem body is ~30 bytes
TOKEN_TTL_S = 12 * 3600.0
CODE_TTL_S = 15 * 60.0
CODE_FAILURES_PER_MINUTE = 20  # wrong codes from one client address
CODE_FAILURES_TOTAL_PER_MINUTE = 200  # from all of them together

# --- Memory and housekeeping ----------------------------------------------------------------
BLOB_MEMORY = 2 << 30  # bytes all rooms' blobs may hold together, by default
PARTIAL_IDLE_S = 300.0  # uploads whose patient sent nothing for this long are abandoned
PRUNE_INTERVAL_S = 60.0  # expired tokens, rooms and revoked connections are swept this often
# A doctor's control messages not yet sent (poses are latest-wins and never queue): past this
# the doctor is closed with CLOSE_TOO_SLOW and reconnects for the full state.
VIEWER_CONTROL_BACKLOG = 256
CLOSE_DRAIN_S = 1.0  # a closing room's doctors get what is queued first, this long at most

# --- Liveness -------------------------------------------------------------------------------
WS_HEARTBEAT_S = 15.0  # a WebSocket peer that does not answer a ping in this time is closed
QUIC_IDLE_TIMEOUT_S = 6.0  # a vanished QUIC patient is noticed this soon (pings every 2 s)

# A doctor that does not take its control messages is closed with this WebSocket code
# (4000 + an HTTP status, as 4401 / 4403 / 4409 are).
CLOSE_TOO_SLOW = 4408


@dataclass(frozen=True)
class Limits:
    """What the relay allows each connection, and all of them together."""

    max_connections: int = 1024  # TCP (HTTPS and WSS) connections at once
    max_connections_per_address: int = 64  # from one address (a trusted proxy's are exempt)
    quic_max_connections: int = 256  # QUIC connections at once (each is one patient)
    handshake_timeout_s: float = 10.0  # TLS handshake
    header_timeout_s: float = 10.0  # a request's head, from the connection or the last response
    body_timeout_s: float = 10.0  # a request's body
    auth_timeout_s: float = 10.0  # a QUIC patient's auth message after its handshake
    http_requests_per_s: float = 50.0  # per connection; a page load is ~40 requests over ~6
    http_burst: int = 200
    patient_messages_per_s: float = 2000.0  # poses at 30 Hz, pings, chunks at 128 MB/s
    patient_burst: int = 4000
    doctor_messages_per_s: float = 20.0  # a doctor only pings: 10 a second at most
    doctor_burst: int = 50
