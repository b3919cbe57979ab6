"""The relay's grants kept in the clinic's database, so a restart (or another instance)
still knows every token it handed out. A doctor's grant lives only as long as the web
session it was issued to: signing out, or the idle logoff, ends the live view too."""

from __future__ import annotations

import secrets
from datetime import UTC, datetime, timedelta

import sqlalchemy as sa

from vrmi.clinic import schema
from vrmi.clinic.database import Database
from vrmi.streaming.grants import Grant, token_hash


def _epoch(at: datetime) -> float:
    return (at.replace(tzinfo=UTC) if at.tzinfo is None else at).timestamp()


class DbGrants:
    """streaming.grants.GrantStore over the `grants` table. idle_s: a web session's idle
    logoff, after which its doctor grants no longer open anything."""

    def __init__(self, db: Database, idle_s: float) -> None:
        self.db, self.idle_s = db, idle_s

    def issue(self, visit_id: str, scope: str, ttl_s: float, *, device_id: int | None = None,
              session_hash: str | None = None) -> str:
        token = secrets.token_urlsafe(32)
        with self.db.session() as s:
            s.add(schema.Grant(token_hash=token_hash(token), visit_id=visit_id, scope=scope,
                               expires_at=schema.utcnow() + timedelta(seconds=ttl_s),
                               device_id=device_id, session_hash=session_hash))
        return token

    def add(self, token_hash: str, grant: Grant) -> None:
        with self.db.session() as s:
            s.add(schema.Grant(token_hash=token_hash, visit_id=grant.room_id, scope=grant.scope,
                               expires_at=datetime.fromtimestamp(grant.expires, UTC),
                               revoked=grant.revoked))

    def get(self, token_hash: str) -> Grant | None:
        with self.db.session() as s:
            row = s.get(schema.Grant, token_hash)
            if row is None:
                return None
            revoked = row.revoked or self._session_over(s, row.session_hash)
            return Grant(row.visit_id, row.scope, _epoch(row.expires_at), revoked)

    def _session_over(self, s, session_hash: str | None) -> bool:
        if session_hash is None:
            return False
        ws = s.get(schema.WebSession, session_hash)
        return (ws is None or ws.ended_at is not None
                or schema.utcnow().timestamp() - _epoch(ws.last_seen_at) > self.idle_s)

    @staticmethod
    def holder(s, token: str | None) -> str:
        """Whom a token was issued to, as an audit actor: a doctor's clinician, a device."""
        row = s.get(schema.Grant, token_hash(token)) if token else None
        if row is None:
            return "anonymous"
        if row.device_id is not None:
            return f"device:{row.device_id}"
        ws = s.get(schema.WebSession, row.session_hash) if row.session_hash else None
        return f"clinician:{ws.clinician_id}" if ws else "anonymous"

    def revoke(self, room_id: str, scope: str) -> None:
        with self.db.session() as s:
            s.execute(sa.update(schema.Grant).where(schema.Grant.visit_id == room_id,
                                                    schema.Grant.scope == scope)
                      .values(revoked=True))

    def revoke_device(self, device_id: int) -> None:
        with self.db.session() as s:
            s.execute(sa.update(schema.Grant).where(schema.Grant.device_id == device_id)
                      .values(revoked=True))

    def prune(self, now: float) -> None:
        with self.db.session() as s:
            s.execute(sa.delete(schema.Grant).where(
                schema.Grant.expires_at < datetime.fromtimestamp(now, UTC)))

    def live_rooms(self) -> set[str]:
        with self.db.session() as s:
            return set(s.scalars(sa.select(schema.Grant.visit_id).distinct().where(
                ~schema.Grant.revoked, schema.Grant.expires_at > schema.utcnow())))
