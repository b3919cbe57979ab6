"""The audit trail: who did what to which patient's record, when, from where.

Append-only and hash-chained: each event's hash covers its own fields and the previous
event's hash, so an event changed, removed or inserted afterwards breaks the chain from
there on, and `verify` says where. Events never carry secrets or personal fields (names,
notes): ids, the action, the outcome and the address.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import threading
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from vrmi.clinic.fields import PATIENT_BIRTH_DATE, PATIENT_NAME
from vrmi.clinic.schema import AuditEvent, Clinician, Patient, Recording, Visit, utcnow
from vrmi.errors import VrmiError

if TYPE_CHECKING:
    from vrmi.clinic.vault import Sealer

GENESIS = "0" * 64
# PostgreSQL: one writer of the chain's head at a time, across server instances, held to the
# transaction's end (a transaction may take it again). SQLite: its write lock, which every
# transaction takes at its start (database.py), does the same; the thread lock is its backup.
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
    postgresql = s.get_bind().dialect.name == "postgresql"
    # Not the thread lock on PostgreSQL: a transaction appending its second event would wait
    # for it while its holder waits for the first event's advisory lock.
    with contextlib.nullcontext() if postgresql else _local:
        if postgresql:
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


def _event(e: AuditEvent) -> dict[str, Any]:
    return {"seq": e.seq, "at": _utc(e.at), "actor": e.actor, "action": e.action,
            "outcome": e.outcome, "visit": e.visit_id, "recording": e.recording_id,
            "address": e.address, "detail": e.detail}


def _recording(r: Recording) -> dict[str, Any]:
    return {"id": r.id, "kind": r.kind, "source": r.source, "created_at": _utc(r.created_at),
            "size": r.size, "sha256": r.sha256, "duration_s": r.duration_s, "parent": r.parent_id}


def _people(s: Session, events: list[AuditEvent]) -> dict[str, dict[str, str]]:
    """The clinicians the events name, by their actor name."""
    ids = {int(a.split(":", 1)[1]) for a in {e.actor for e in events}
           if a.startswith("clinician:") and a.split(":", 1)[1].isdigit()}
    return {f"clinician:{c.id}": {"username": c.username, "display_name": c.display_name,
                                  "role": c.role}
            for c in s.scalars(sa.select(Clinician).where(Clinician.id.in_(ids)))} if ids else {}


def export_patient(s: Session, patient_id: str, sealer: Sealer | None = None) -> dict[str, Any]:
    """What a disclosure request needs: every event about the patient (who: actor, what:
    action and outcome, when: at, from where: address), the clinicians those events name,
    and the patient's visits and recordings. sealer: opens the name and birth date; without
    it they are left out. A deleted patient's events are still there."""
    patient = s.get(Patient, patient_id)
    visits = list(s.scalars(sa.select(Visit).where(Visit.patient_id == patient_id)
                            .order_by(Visit.created_at, Visit.id)))
    ids = [v.id for v in visits]
    events = list(s.scalars(sa.select(AuditEvent).where(
        sa.or_(AuditEvent.patient_id == patient_id, AuditEvent.visit_id.in_(ids)))
        .order_by(AuditEvent.seq)))
    if patient is None and not events:
        raise VrmiError(f"patient {patient_id}: no such patient, and no audit event about one")
    recordings: dict[str, list[dict[str, Any]]] = {i: [] for i in ids}
    for r in s.scalars(sa.select(Recording).where(Recording.visit_id.in_(ids))
                       .order_by(Recording.created_at, Recording.id)):
        recordings[r.visit_id].append(_recording(r))
    about: dict[str, Any] = {"id": patient_id, "exists": patient is not None}
    if patient is not None:
        about |= {"reference": patient.reference, "owner": f"clinician:{patient.owner_id}",
                  "created_at": _utc(patient.created_at)}
        if sealer is not None:
            about |= {"name": sealer.open_text(patient.name_sealed, PATIENT_NAME),
                      "birth_date": sealer.open_text(patient.birth_date_sealed,
                                                          PATIENT_BIRTH_DATE)}
    return {"patient": about, "exported_at": _utc(utcnow()),
            "events": [_event(e) for e in events], "people": _people(s, events),
            "visits": [{"id": v.id, "state": v.state, "protocol": v.protocol,
                        "clinician": f"clinician:{v.clinician_id}", "created_at": _utc(v.created_at),
                        "closed_at": _utc(v.closed_at) if v.closed_at else None,
                        "recordings": recordings[v.id]} for v in visits]}
