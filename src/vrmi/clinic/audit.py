"""The audit trail: who did what to which patient's record, when, from where.

Append-only and hash-chained: each event's hash covers its own fields and the previous
event's hash, so an event changed, removed or inserted afterwards breaks the chain from
there on, and `verify` says where. Events never carry secrets or personal fields (names,
notes): ids, the action, the outcome and the address.
"""

from __future__ import annotations

import hashlib
import json
import threading
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from vrmi.clinic.schema import AuditEvent, utcnow

GENESIS = "0" * 64
# PostgreSQL: one writer of the chain's head at a time, across server instances.
_PG_LOCK = 0x7672_6D69
_local = threading.Lock()


def _utc(at: datetime) -> str:
    # SQLite hands times back without their zone; they were stored as UTC.
    at = at.replace(tzinfo=UTC) if at.tzinfo is None else at.astimezone(UTC)
    return at.isoformat(timespec="microseconds")


def event_hash(e: AuditEvent) -> str:
    fields = {"seq": e.seq, "at": _utc(e.at), "actor": e.actor, "action": e.action,
              "outcome": e.outcome, "patient": e.patient_id, "visit": e.visit_id,
              "recording": e.recording_id, "address": e.address, "detail": e.detail}
    body = json.dumps(fields, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256((e.prev_hash + body).encode()).hexdigest()


def record(s: Session, actor: str, action: str, *, outcome: str = "ok",
           patient_id: str | None = None, visit_id: str | None = None,
           recording_id: str | None = None, address: str | None = None,
           detail: dict[str, Any] | None = None) -> AuditEvent:
    """Append one event in the caller's transaction: it commits with what it records.
    actor: "clinician:ID", "device:ID", "system" or "anonymous"."""
    with _local:
        if s.get_bind().dialect.name == "postgresql":
            s.execute(sa.text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_LOCK})
        head = s.execute(sa.select(AuditEvent.seq, AuditEvent.hash)
                         .order_by(AuditEvent.seq.desc()).limit(1)).first()
        e = AuditEvent(seq=(head.seq + 1) if head else 1, at=utcnow(), actor=actor, action=action,
                       outcome=outcome, patient_id=patient_id, visit_id=visit_id,
                       recording_id=recording_id, address=address, detail=detail or {},
                       prev_hash=head.hash if head else GENESIS)
        e.hash = event_hash(e)
        s.add(e)
        s.flush()
    return e


@dataclass(frozen=True)
class Verdict:
    events: int  # how many were checked
    broken_at: int | None  # the seq of the first event that fails, None if the chain holds
    reason: str = ""


def verify(s: Session, batch: int = 1000) -> Verdict:
    """Walk the whole chain in order; the first event whose hash, link or number is wrong."""
    prev, expect, n, last = GENESIS, 1, 0, 0
    while True:
        rows = s.scalars(sa.select(AuditEvent).where(AuditEvent.seq > last)
                         .order_by(AuditEvent.seq).limit(batch)).all()
        if not rows:
            return Verdict(n, None)
        for e in rows:
            if e.seq != expect:
                return Verdict(n, expect, f"event {expect} is missing")
            if e.prev_hash != prev:
                return Verdict(n, e.seq, "does not follow the event before it")
            if event_hash(e) != e.hash:
                return Verdict(n, e.seq, "its fields were changed after it was recorded")
            prev, expect, n, last = e.hash, expect + 1, n + 1, e.seq
