"""The error every session reader and writer raises."""

from vrmi.errors import VrmiError


class SessionError(VrmiError):
    """A session file that cannot be written or read; the message starts with its path."""
