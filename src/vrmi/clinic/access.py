"""Who may see which patient: its owner, the clinicians it is shared with, and admins.

A record a clinician may not see gets the same answer as one that does not exist (404), so
ids cannot be probed. A disabled account sees nothing. Refusals are audited; they leave
through the caller's transaction, which rolls back, so `session(db)` records their event
afterwards in a transaction of its own.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, cast

import sqlalchemy as sa
from sqlalchemy.orm import Session

from vrmi.clinic import audit
from vrmi.clinic.database import Database
from vrmi.clinic.schema import ROLES, Clinician, Patient, PatientShare, Recording, Visit
from vrmi.errors import VrmiError

__all__ = ["ROLES", "AccessDenied", "Refusal", "actor", "can_see_patient", "changed", "require_owner",
           "require_patient", "require_recording", "require_visit", "session", "share",
           "shared_with", "unshare", "visible_patients"]

_ID = re.compile(r"[A-Za-z0-9-]{1,32}")


class Refusal(VrmiError):
    """A request refused. status: the HTTP status the API answers; event: the audit event
    (audit.record's keyword arguments) that `session` records for it, None for none."""

    def __init__(self, message: str, status: int, event: dict[str, Any] | None = None) -> None:
        super().__init__(message)
        self.status, self.event = status, event


class AccessDenied(Refusal):
    """A record the clinician may not see (404, as if it did not exist) or change (403)."""


def actor(clinician: Clinician) -> str:
    """The audit trail's name for a clinician: "clinician:ID"."""
    return f"clinician:{clinician.id}"


@contextmanager
def session(db: Database) -> Iterator[Session]:
    """db.session(), and a Refusal raised in it audited after the rollback, in its own
    transaction (a refused redemption is kept for the clinician's notices)."""
    try:
        with db.session() as s:
            yield s
    except Refusal as e:
        if e.event is not None:
            with db.session() as s:
                audit.record(s, **e.event)
        raise


def changed(s: Session, statement: sa.Update | sa.Delete) -> int:
    """Run an UPDATE or DELETE; -> how many rows it changed."""
    return cast(sa.CursorResult, s.execute(statement)).rowcount


def visible_patients(clinician: Clinician) -> sa.Select[Patient]:
    """The patients this clinician may see, as a query to refine (order, filter, page)."""
    q = sa.select(Patient)
    if clinician.disabled:
        return q.where(sa.false())
    if clinician.role == "admin":
        return q
    shared = sa.select(PatientShare.patient_id).where(PatientShare.clinician_id == clinician.id)
    return q.where(sa.or_(Patient.owner_id == clinician.id, Patient.id.in_(shared)))


def _visible_ids(clinician: Clinician) -> sa.Select[str]:
    return visible_patients(clinician).with_only_columns(Patient.id)


def _clean(record_id: object) -> str | None:
    """An id as the tables hold them, None for anything else (never looked up)."""
    return record_id if isinstance(record_id, str) and _ID.fullmatch(record_id) else None


def _not_found(what: str, record_id: object, clinician: Clinician, address: str | None,
               **ids: str | None) -> AccessDenied:
    shown = _clean(record_id) or "(not an id)"
    return AccessDenied(f"{what} {shown}: not found", 404, event=dict(
        actor=actor(clinician), action=f"open_{what}", outcome="denied", address=address, **ids))


def can_see_patient(s: Session, clinician: Clinician, patient_id: str) -> bool:
    pid = _clean(patient_id)
    return pid is not None and s.scalar(
        _visible_ids(clinician).where(Patient.id == pid)) is not None


def require_patient(s: Session, clinician: Clinician, patient_id: str,
                    address: str | None = None) -> Patient:
    """The patient, or AccessDenied 404 (absent, or not this clinician's to see)."""
    pid = _clean(patient_id)
    p = s.scalars(visible_patients(clinician).where(Patient.id == pid)).first() if pid else None
    if p is None:
        raise _not_found("patient", patient_id, clinician, address, patient_id=pid)
    return p


def require_visit(s: Session, clinician: Clinician, visit_id: str,
                  address: str | None = None) -> Visit:
    vid = _clean(visit_id)
    v = s.scalars(sa.select(Visit).where(
        Visit.id == vid, Visit.patient_id.in_(_visible_ids(clinician)))).first() if vid else None
    if v is None:
        # The event names the patient whose visit was tried, for that patient's disclosure.
        pid = s.scalar(sa.select(Visit.patient_id).where(Visit.id == vid)) if vid else None
        raise _not_found("visit", visit_id, clinician, address, patient_id=pid, visit_id=vid)
    return v


def require_recording(s: Session, clinician: Clinician, recording_id: str,
                      address: str | None = None) -> Recording:
    rid = _clean(recording_id)
    r = s.scalars(sa.select(Recording).join(Visit, Recording.visit_id == Visit.id).where(
        Recording.id == rid, Visit.patient_id.in_(_visible_ids(clinician)))).first() if rid else None
    if r is None:
        found = s.execute(sa.select(Visit.patient_id, Visit.id).join(
            Recording, Recording.visit_id == Visit.id).where(Recording.id == rid)).first() if rid else None
        raise _not_found("recording", recording_id, clinician, address, recording_id=rid,
                         patient_id=found.patient_id if found else None,
                         visit_id=found.id if found else None)
    return r


def require_owner(s: Session, clinician: Clinician, patient_id: str, action: str,
                  address: str | None = None) -> Patient:
    """The patient, for a change only its owner or an admin may make (share, delete):
    404 when not visible, 403 when visible through a share only."""
    p = require_patient(s, clinician, patient_id, address)
    if clinician.role != "admin" and p.owner_id != clinician.id:
        raise AccessDenied(f"patient {p.id}: only its owner or an admin may {action} it", 403,
                           event=dict(actor=actor(clinician), action=f"{action}_patient",
                                      outcome="denied", patient_id=p.id, address=address))
    return p


def share(s: Session, owner: Clinician, patient_id: str, other_id: int,
          address: str | None = None) -> bool:
    """Let clinician other_id see the patient too; -> False when they already could."""
    p = require_owner(s, owner, patient_id, "share", address)
    other = s.get(Clinician, other_id)
    if other is None or other.disabled:
        raise Refusal(f"clinician {other_id}: no such active account", 404)
    if other.id == p.owner_id or s.get(PatientShare, (p.id, other.id)) is not None:
        return False
    s.add(PatientShare(patient_id=p.id, clinician_id=other.id))
    audit.record(s, actor(owner), "share_patient", patient_id=p.id, address=address,
                 detail={"with": other.id})
    return True


def unshare(s: Session, owner: Clinician, patient_id: str, other_id: int,
            address: str | None = None) -> bool:
    """Stop sharing the patient with clinician other_id; -> False when it was not shared."""
    p = require_owner(s, owner, patient_id, "unshare", address)
    gone = changed(s, sa.delete(PatientShare).where(
        PatientShare.patient_id == p.id, PatientShare.clinician_id == other_id))
    if gone:
        audit.record(s, actor(owner), "unshare_patient", patient_id=p.id, address=address,
                     detail={"with": other_id})
    return bool(gone)


def shared_with(s: Session, clinician: Clinician, patient_id: str,
                address: str | None = None) -> list[int]:
    """The ids of the clinicians the patient is shared with (its owner apart)."""
    p = require_patient(s, clinician, patient_id, address)
    return list(s.scalars(sa.select(PatientShare.clinician_id)
                          .where(PatientShare.patient_id == p.id).order_by(PatientShare.clinician_id)))
