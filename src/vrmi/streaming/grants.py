"""The relay's grants: which token opens which room, as patient or doctor.

Tokens are stored only as SHA-256 hashes; a leaked registry dump (or a log line) cannot be
replayed. `MemoryGrants` is the relay alone's store (gone at restart); the clinic's server
keeps them in its database (`vrmi.clinic.grants`) behind the same small interface.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Protocol


def token_hash(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


@dataclass
class Grant:
    room_id: str
    scope: str
    expires: float  # time.time()
    revoked: bool = False


class GrantStore(Protocol):
    def add(self, token_hash: str, grant: Grant) -> None: ...

    def get(self, token_hash: str) -> Grant | None: ...

    def revoke(self, room_id: str, scope: str) -> None: ...

    def prune(self, now: float) -> None:
        """Forget grants expired by now (a revoked one answers 403 until it expires)."""

    def live_rooms(self) -> set[str]:
        """The rooms that an unexpired, unrevoked grant still opens."""


class MemoryGrants:
    def __init__(self) -> None:
        self._grants: dict[str, Grant] = {}

    def add(self, token_hash: str, grant: Grant) -> None:
        self._grants[token_hash] = grant

    def get(self, token_hash: str) -> Grant | None:
        return self._grants.get(token_hash)

    def revoke(self, room_id: str, scope: str) -> None:
        for g in self._grants.values():
            if g.room_id == room_id and g.scope == scope:
                g.revoked = True

    def prune(self, now: float) -> None:
        self._grants = {h: g for h, g in self._grants.items() if g.expires > now}

    def live_rooms(self) -> set[str]:
        return {g.room_id for g in self._grants.values() if not g.revoked}
