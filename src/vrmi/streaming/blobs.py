"""A room's blobs (hand model, texture, recording, key frames, meshes): the relay's memory
budget for them, an upload still arriving, and where they are kept besides memory."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

from vrmi.streaming.limits import BLOB_MEMORY


class BlobKeeper(Protocol):
    """Keeps a room's blobs beyond the relay's memory (the clinic's storage): chunks as they
    arrive, so an upload resumes after a restart, and each whole blob before it is
    acknowledged. Raising BlobRefused refuses the blob with its reason."""

    def chunk(self, room_id: str, name: str, digest: str, index: int, data: bytes) -> None: ...

    def resume(self, room_id: str, name: str, digest: str, size: int) -> dict[int, bytes]:
        """The chunks kept of this blob's upload so far (none after a clean finish)."""

    def stored(self, room_id: str, name: str, digest: str, data: bytes) -> None:
        """The whole blob, checked: keep it before the patient is told it is stored."""

    def restore(self, room_id: str) -> dict[str, bytes]:
        """A reopened room's newest blob of each kind, as it was stored."""


@dataclass
class Partial:
    size: int
    count: int
    chunks: dict[int, bytes] = field(default_factory=dict)

    def missing(self) -> list[int]:
        return [i for i in range(self.count) if i not in self.chunks]


@dataclass
class Blob:
    digest: str  # hex SHA-256
    data: bytes


class BlobMemory:
    """The bytes the rooms' blobs hold, stored or arriving, against one limit for the relay.

    A room may hold up to MAX_BLOB per blob kind, and as much again arriving; many rooms
    together would run a relay out of memory. An offer is reserved its whole size when it is
    accepted, so the relay answers one it cannot hold at once (`refused`), not halfway; a
    reservation ends with the blob's next version, a room's closing, or PARTIAL_IDLE_S
    without a message from the room's patient (Registry.prune).
    """

    def __init__(self, limit: int = BLOB_MEMORY) -> None:
        self.limit, self.used = int(limit), 0

    def reserve(self, size: int) -> bool:
        if self.used + size > self.limit:
            return False
        self.used += size
        return True

    def release(self, size: int) -> None:
        self.used -= size
