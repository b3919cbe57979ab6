"""What the live job and an upload publish to: a small protocol, so the pipeline needs
none of the transport's objects."""

from __future__ import annotations

import asyncio
from typing import Protocol

from vrmi.streaming.wire import WirePose


class PoseSink(Protocol):
    """Where the live job and an upload publish (vrmi.streaming.publisher.Publisher is one).
    Called on the event loop."""

    def clock_us(self) -> int:
        """Now, in microseconds, on the clock the poses' capture times are given in."""
        ...

    def set_stream(self, stream: dict) -> None:
        """The stream's hello (handmodel.stream_info), sent before the poses."""
        ...

    def publish_pose(self, pose: WirePose) -> None:
        """The newest pose; one not yet sent may be replaced by the next."""
        ...

    def publish_blob(self, name: str, data: bytes) -> asyncio.Future:
        """A blob sent whole -> a future done once it is stored, failed with a VrmiError
        when it was refused, cancelled when a newer blob of the name replaced it."""
        ...
