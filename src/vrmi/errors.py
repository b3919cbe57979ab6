"""The one error type commands turn into a single clear line and a non-zero exit."""


class VrmiError(Exception):
    """Bad input or an impossible request: the message names the thing and the cause."""
