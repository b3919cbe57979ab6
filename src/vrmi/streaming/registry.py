"""All rooms and their tokens: who may enter which room, as patient or doctor, and the
patient's short codes. Tokens: 256-bit random, expiring, revocable, kept by a GrantStore
(grants.py) as hashes only."""

from __future__ import annotations

import hashlib
import logging
import secrets
import time
from collections.abc import Callable

from vrmi.streaming.blobs import Blob, BlobKeeper, BlobMemory
from vrmi.streaming.errors import AuthError
from vrmi.streaming.grants import Grant, GrantStore, MemoryGrants, token_hash
from vrmi.streaming.guard import WrongGuesses
from vrmi.streaming.limits import (
    BLOB_MEMORY,
    CODE_FAILURES_PER_MINUTE,
    CODE_FAILURES_TOTAL_PER_MINUTE,
    CODE_TTL_S,
    PARTIAL_IDLE_S,
    TOKEN_TTL_S,
)
from vrmi.streaming.log import event
from vrmi.streaming.rooms import DOCTOR, PATIENT, Room

# Short codes: no 0/O, 1/I/L, U (it reads as V); 8 of them is ~39 bits, and a
# code is single-use, short-lived and throttled.
CODE_ALPHABET = "ABCDEFGHJKMNPQRSTVWXYZ23456789"
# A room closed for good: the doctor's page reads this reason (its WebSocket close, or the
# answer of /api/room) and stops reconnecting. 403, as any refused token: patients stop too.
CLOSED = (403, "room closed")


class Registry:
    """All rooms and their tokens. Tokens: 256-bit random, expiring, revocable.

    grants: where the grants are kept (memory by default); keeper: where the rooms' blobs
    are kept besides memory; may_reopen(room_id): whether a room that a valid grant names
    but this process does not hold (after a restart, or on another instance) may be
    opened; without it such a room is closed. on_open(room): each room as it is opened
    (the clinic's fan-out to other instances subscribes to it)."""

    def __init__(self, token_ttl_s: float = TOKEN_TTL_S, code_ttl_s: float = CODE_TTL_S,
                 blob_memory: int = BLOB_MEMORY, grants: GrantStore | None = None,
                 keeper: BlobKeeper | None = None,
                 may_reopen: Callable[[str], bool] | None = None,
                 on_open: Callable[[Room], object] | None = None) -> None:
        self.token_ttl_s, self.code_ttl_s = token_ttl_s, code_ttl_s
        self.blob_memory = BlobMemory(blob_memory)  # shared by all rooms
        self.rooms: dict[str, Room] = {}
        self.grants = grants if grants is not None else MemoryGrants()
        self.keeper, self.may_reopen, self.on_open = keeper, may_reopen, on_open
        self._codes: dict[str, tuple[str, float]] = {}  # code -> (room id, expires)
        self.wrong_codes = WrongGuesses(CODE_FAILURES_PER_MINUTE, CODE_FAILURES_TOTAL_PER_MINUTE)

    def _issue(self, room_id: str, scope: str) -> str:
        token = secrets.token_urlsafe(32)
        self.grants.add(token_hash(token), Grant(room_id, scope, time.time() + self.token_ttl_s))
        return token

    def _new_code(self, room_id: str) -> str:
        raw = "".join(secrets.choice(CODE_ALPHABET) for _ in range(8))
        code = f"{raw[:4]}-{raw[4:]}"
        self._codes[code] = (room_id, time.time() + self.code_ttl_s)
        return code

    def create_room(self, room_id: str | None = None) -> tuple[Room, str, str, str]:
        """room_id: one the other server instances know it by; fresh by default.
        -> (room, doctor token, patient token, patient short code)."""
        room = self.open_room(room_id or secrets.token_hex(8))
        return room, self._issue(room.id, DOCTOR), self._issue(room.id, PATIENT), self._new_code(room.id)

    def open_room(self, room_id: str) -> Room:
        """The room of this id, opened with the blobs its keeper holds if it is not open."""
        room = self.rooms.get(room_id)
        if room is None:
            room = self.rooms[room_id] = Room(room_id, self.blob_memory, self.keeper)
            for name, data in (self.keeper.restore(room_id) if self.keeper else {}).items():
                if self.blob_memory.reserve(len(data)):
                    room.blobs[name] = Blob(hashlib.sha256(data).hexdigest(), data)
                else:
                    event("blob_not_restored", logging.WARNING, room=room_id, blob=name,
                          bytes=len(data))
            if self.on_open is not None:
                self.on_open(room)
        return room

    def authorize(self, token: str | None, scope: str) -> Room:
        """The room a token opens for scope; AuthError 401 or 403 otherwise."""
        grant = self.grants.get(token_hash(token)) if token else None
        if grant is None:
            raise AuthError(401, "no valid token")
        if grant.revoked:
            # Closing a room revokes its tokens: its pages are told it is closed, for good.
            raise AuthError(*(CLOSED if self._gone(grant.room_id) else (403, "token revoked")))
        if time.time() > grant.expires:
            raise AuthError(401, "token expired")
        if grant.scope != scope:
            raise AuthError(403, f"a {grant.scope} token cannot act as {scope}")
        room = self.rooms.get(grant.room_id)
        if room is None:
            if self._gone(grant.room_id):
                raise AuthError(*CLOSED)
            room = self.open_room(grant.room_id)
        return room

    def _gone(self, room_id: str) -> bool:
        """A room this process does not hold and may not open again: closed for good."""
        return room_id not in self.rooms and (self.may_reopen is None or not self.may_reopen(room_id))

    def redeem(self, code: str, client: str | None = None) -> str:
        """A short code -> a fresh patient token. Single-use; failures are throttled per
        client address (so one client cannot lock out the others), with an overall cap."""
        if self.wrong_codes.blocked(client):
            raise AuthError(429, "too many wrong codes; wait a minute")
        entry = self._codes.pop(str(code).strip().upper(), None)
        if entry is None or time.time() > entry[1] or entry[0] not in self.rooms:
            self.wrong_codes.failed(client)
            raise AuthError(401, "no valid code")
        return self._issue(entry[0], PATIENT)

    def revoke(self, room: Room, scope: str) -> None:
        self.grants.revoke(room.id, scope)
        if scope == PATIENT:
            self._codes = {c: v for c, v in self._codes.items() if v[0] != room.id}

    def reinvite(self, room: Room) -> tuple[str, str]:
        """Revoke the patient's tokens and codes; -> (new patient token, new code)."""
        self.revoke(room, PATIENT)
        return self._issue(room.id, PATIENT), self._new_code(room.id)

    def close_room(self, room: Room) -> None:
        self.revoke(room, PATIENT)
        self.revoke(room, DOCTOR)
        if self.rooms.pop(room.id, None) is not None:
            room.drop_blobs()

    def prune(self) -> list[Room]:
        """Forget expired grants and codes (a revoked one answers 403 until it expires), rooms
        that no unexpired, unrevoked token opens any more, and abandoned uploads; -> the rooms
        removed (the caller closes their connections)."""
        now = time.time()
        self.grants.prune(now)
        self._codes = {c: v for c, v in self._codes.items() if v[1] > now}
        self.wrong_codes.forget_old(now)
        live = self.grants.live_rooms()
        gone = [r for rid, r in self.rooms.items() if rid not in live]
        for room in gone:
            self.close_room(room)
        for room in self.rooms.values():
            room.drop_idle_partials(PARTIAL_IDLE_S)
        return gone
