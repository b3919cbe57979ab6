"""One doctor's outbox on the relay: what is still to be sent to it, and what a slow one loses.

Transport-free, like rooms.py, which fills it; server.py's doctor handler empties it.
"""

from __future__ import annotations

import asyncio
from collections import deque

from vrmi.streaming.limits import VIEWER_CONTROL_BACKLOG


class Viewer:
    """One doctor's outbox: control messages in order, poses latest-wins.

    A slow doctor never builds a queue of stale poses: a pose that has not
    gone out yet is replaced by the next one (and counted in .replaced). A state
    message holds the whole room (its blobs too), so a new one replaces the states and
    blob notices still waiting; no other control message is dropped: past control_limit
    unsent, the outbox is emptied and .behind set, and the relay closes the doctor
    (limits.CLOSE_TOO_SLOW), which reconnects and gets the whole state, rather than miss
    a notice without knowing.
    """

    def __init__(self, control_limit: int = VIEWER_CONTROL_BACKLOG) -> None:
        self._pose: bytes | None = None
        self._controls: deque[tuple[bytes, bool]] = deque()  # (message, a later state holds it)
        self._limit = control_limit
        self._ready = asyncio.Event()
        self.replaced = 0
        self.behind = asyncio.Event()

    @property
    def pending(self) -> bool:
        """Whether a message is still waiting to go out."""
        return bool(self._controls) or self._pose is not None

    def push_pose(self, data: bytes) -> None:
        if self.behind.is_set():
            return
        if self._pose is not None:
            self.replaced += 1
        self._pose = data
        self._ready.set()

    def push_control(self, data: bytes, in_state: bool = False) -> None:
        """in_state: a later state message tells what this one does (a blob notice)."""
        if self.behind.is_set():  # being closed: its reconnection brings the whole state
            return
        if len(self._controls) >= self._limit:
            self._controls.clear()
            self._pose = None
            self.behind.set()
            return
        self._controls.append((data, in_state))
        self._ready.set()

    def push_state(self, data: bytes) -> None:
        self._controls = deque(c for c in self._controls if not c[1])
        self.push_control(data, in_state=True)

    async def next(self) -> bytes:
        while True:
            if self._controls:
                return self._controls.popleft()[0]
            if self._pose is not None:
                data, self._pose = self._pose, None
                return data
            self._ready.clear()
            await self._ready.wait()
