"""What goes wrong in streaming, one class per cause, for the relay and the patient's side.

WireError is a ValueError (bad bytes are bad input); AuthError carries the HTTP status the
relay answers with; Refused and BlobRefused reach a command's user, so they are VrmiErrors.
"""

from __future__ import annotations

from vrmi.errors import VrmiError


class WireError(ValueError):
    """A malformed, truncated or unsupported frame."""


class AuthError(Exception):
    """status: 401 (no valid token), 403 (a token that may not do this) or 429 (throttled)."""

    def __init__(self, status: int, reason: str) -> None:
        super().__init__(reason)
        self.status, self.reason = status, reason


class Refused(VrmiError):
    """The server turned the token away (401/403): retrying cannot help."""


class BlobRefused(VrmiError):
    """The relay would not take a blob (no memory left for it, or the clinic could not keep
    it); the stream goes on."""
