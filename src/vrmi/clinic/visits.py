"""Patients, visits, recordings and notes: the clinic's records, each change audited.

Plain functions over a Session (the caller's transaction, `access.session(db)`). The ones
that look a record up by id for a clinician check access themselves; the ones handed a
Visit trust their caller to have got it from `access.require_visit` or a device credential
(`invitations.device_for`), and loaded in the same session; they take the audit trail's
`actor` ("clinician:ID", "device:ID"). `address`: the client's address, for the audit trail.

Names and birth dates are sealed, so the database cannot search them: a search decrypts
the names of the patients the clinician may see, in the server (the page is cut after).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from datetime import UTC, date, datetime

import sqlalchemy as sa
from sqlalchemy.orm import Session

from vrmi.clinic import audit
from vrmi.clinic.access import Refusal, require_owner, require_patient, visible_patients
from vrmi.clinic.access import actor as clinician_actor
from vrmi.clinic.fields import NOTE_BODY as NOTE
from vrmi.clinic.fields import PATIENT_BIRTH_DATE as BIRTH_DATE
from vrmi.clinic.fields import PATIENT_NAME as NAME
from vrmi.clinic.schema import (
    RECORDING_KINDS,
    Clinician,
    Device,
    Invitation,
    Note,
    Patient,
    Recording,
    Visit,
    utcnow,
)
from vrmi.clinic.vault import Sealer

SOURCES = ("upload", "live", "job")
# A visit's state has two parts. Its stored one, kept in `state`, survives a restart: waiting
# (for the patient's recording), processing (a job runs on an upload), ready (a session is
# stored), closed (the end). Where it may go from each (processing -> waiting: a failed job,
# the patient may send again):
TRANSITIONS = {
    "waiting": ("processing", "ready", "closed"),
    "processing": ("waiting", "ready", "closed"),
    "ready": ("processing", "closed"),
    "closed": (),
}
# Its live one, what the patient is doing now: connected, or recording (a live take being
# kept, an upload arriving). A restart ends every connection, so it is not stored as a state
# but as a lease (`live`, `live_until`) that the server holding the patient renews
# (clinic/presence.py): one that crashed lets its leases lapse, and any server reads it.
LIVE = ("connected", "recording")
MAX_TEXT = 64  # a reference, a protocol's name, a search
MAX_NOTE = 20_000
_SHA256 = re.compile(r"[0-9a-f]{64}")


@dataclass(frozen=True)
class PatientView:
    """A patient as a clinician sees it: its sealed fields opened."""

    id: str
    owner_id: int
    reference: str | None
    name: str | None
    birth_date: date | None
    created_at: datetime
    last_visit_at: datetime | None


@dataclass(frozen=True)
class NoteView:
    id: int
    visit_id: str
    recording_id: str | None
    t_us: int | None
    t_end_us: int | None
    author_id: int | None
    body: str
    created_at: datetime


def _text(value: str | None, what: str, limit: int = MAX_TEXT) -> str | None:
    if value is None:
        return None
    value = value.strip()
    if not value or len(value) > limit:
        raise Refusal(f"{what}: 1 to {limit} characters", 400)
    return value


def _view(sealer: Sealer, p: Patient, last_visit_at: datetime | None) -> PatientView:
    born = sealer.open_text(p.birth_date_sealed, BIRTH_DATE)
    return PatientView(p.id, p.owner_id, p.reference, sealer.open_text(p.name_sealed, NAME),
                       date.fromisoformat(born) if born else None, p.created_at, last_visit_at)


def create_patient(s: Session, sealer: Sealer, clinician: Clinician, *,
                   reference: str | None = None, name: str | None = None,
                   birth_date: date | None = None, address: str | None = None) -> PatientView:
    """A new patient owned by `clinician`; name and birth date are stored sealed."""
    if clinician.disabled:
        raise Refusal("a disabled account cannot create patients", 403)
    p = Patient(owner_id=clinician.id, reference=_text(reference, "reference"),
                name_sealed=sealer.seal_text(_text(name, "name", 256), NAME),
                birth_date_sealed=sealer.seal_text(birth_date.isoformat() if birth_date else None,
                                                   BIRTH_DATE))
    s.add(p)
    s.flush()
    audit.record(s, clinician_actor(clinician), "create_patient", patient_id=p.id, address=address)
    return _view(sealer, p, None)


def _last_visit() -> sa.ScalarSelect[datetime]:
    return (sa.select(sa.func.max(Visit.created_at)).where(Visit.patient_id == Patient.id)
            .correlate(Patient).scalar_subquery())


def _matches(sealer: Sealer, needle: str, pid: str, reference: str | None,
             name_sealed: bytes | None) -> bool:
    return any(needle in (field or "").casefold()
               for field in (pid, reference, sealer.open_text(name_sealed, NAME)))


def list_patients(s: Session, sealer: Sealer, clinician: Clinician, *, search: str | None = None,
                  limit: int = 50, offset: int = 0, address: str | None = None) -> list[PatientView]:
    """The patients the clinician may see, the most recently visited (or created) first.
    search: a part of the id, the reference or the name, any case (blank: no search)."""
    if not 1 <= limit <= 500 or offset < 0:
        raise Refusal(f"limit {limit}, offset {offset}: limit 1 to 500, offset 0 or more", 400)
    last = _last_visit()
    order = (sa.func.coalesce(last, Patient.created_at).desc(), Patient.id)
    q = visible_patients(clinician).add_columns(last).order_by(*order)
    needle = _text(search, "search") if search and search.strip() else None
    if needle is not None:
        # Every visible patient's name is opened here: the database holds them sealed.
        rows = s.execute(q.with_only_columns(Patient.id, Patient.reference, Patient.name_sealed))
        hits = [r.id for r in rows if _matches(sealer, needle.casefold(), *r)]
        q = q.where(Patient.id.in_(hits[offset:offset + limit]))
    else:
        q = q.limit(limit).offset(offset)
    page = [_view(sealer, p, at) for p, at in s.execute(q)]
    # The search itself is not kept: it may be a name.
    audit.record(s, clinician_actor(clinician), "list_patients", address=address,
                 detail={"shown": len(page), "searched": needle is not None})
    return page


def get_patient(s: Session, sealer: Sealer, clinician: Clinician, patient_id: str,
                address: str | None = None) -> PatientView:
    p = require_patient(s, clinician, patient_id, address)
    audit.record(s, clinician_actor(clinician), "view_patient", patient_id=p.id, address=address)
    return _view(sealer, p, s.scalar(sa.select(_last_visit()).where(Patient.id == p.id)))


def delete_patient(s: Session, clinician: Clinician, patient_id: str,
                   address: str | None = None) -> list[str]:
    """Delete the patient and everything of theirs (the database cascades); -> the object
    keys of their recordings, for the caller to delete from the object store once committed."""
    p = require_owner(s, clinician, patient_id, "delete", address)
    keys = list(s.scalars(sa.select(Recording.object_key).join(Visit, Recording.visit_id == Visit.id)
                          .where(Visit.patient_id == p.id).order_by(Recording.object_key)))
    visits = s.scalar(sa.select(sa.func.count()).select_from(Visit).where(Visit.patient_id == p.id))
    s.execute(sa.delete(Patient).where(Patient.id == p.id))
    s.expunge(p)
    audit.record(s, clinician_actor(clinician), "delete_patient", patient_id=p.id, address=address,
                 detail={"visits": visits, "recordings": len(keys)})
    return keys


def create_visit(s: Session, clinician: Clinician, patient_id: str, *, protocol: str = "standard",
                 address: str | None = None) -> Visit:
    """A new visit of the patient, waiting for its device (`invitations.issue_invitation`)."""
    p = require_patient(s, clinician, patient_id, address)
    v = Visit(patient_id=p.id, clinician_id=clinician.id, protocol=_text(protocol, "protocol"))
    s.add(v)
    s.flush()
    audit.record(s, clinician_actor(clinician), "create_visit", patient_id=p.id, visit_id=v.id,
                 address=address, detail={"protocol": v.protocol})
    return v


def list_visits(s: Session, clinician: Clinician, patient_id: str,
                address: str | None = None) -> list[Visit]:
    """The patient's visits, newest first."""
    p = require_patient(s, clinician, patient_id, address)
    audit.record(s, clinician_actor(clinician), "list_visits", patient_id=p.id, address=address)
    return list(s.scalars(sa.select(Visit).where(Visit.patient_id == p.id)
                          .order_by(Visit.created_at.desc(), Visit.id)))


def set_state(s: Session, visit: Visit, state: str, *, actor: str,
              address: str | None = None) -> None:
    """Move the visit's stored state along TRANSITIONS; the same state again changes nothing."""
    if state == visit.state:
        return
    if state not in TRANSITIONS.get(visit.state, ()):
        raise Refusal(f"visit {visit.id}: cannot go from {visit.state} to {state}", 409)
    if state == "closed":
        close_visit(s, visit, actor=actor, address=address)
        return
    before = shown_state(visit)
    visit.state = state
    _audit_state(s, visit, before, actor, address)
    s.flush()


def _aware(at: datetime) -> datetime:
    return at if at.tzinfo else at.replace(tzinfo=UTC)  # SQLite gives it back without its zone


def live_state(visit: Visit, now: datetime | None = None) -> str | None:
    """What the patient is doing now (LIVE), if a server's lease on it still holds."""
    if visit.live is None or visit.live_until is None or visit.state == "closed":
        return None
    return visit.live if _aware(visit.live_until) > (now or utcnow()) else None


def shown_state(visit: Visit, now: datetime | None = None) -> str:
    """The state the clinician sees: a recording under way first, then a job running, then
    the patient connected, then the stored state (waiting, ready, closed)."""
    live = live_state(visit, now)
    if live == "recording" or (live == "connected" and visit.state != "processing"):
        return live
    return visit.state


def set_live(s: Session, visit: Visit, live: str | None, until: datetime | None, *,
             actor: str) -> None:
    """The live part of the visit's state, held until `until` unless renewed; None: the
    patient left. Audited when the state the clinician sees changes, not on each renewal."""
    if live is not None and live not in LIVE:
        raise ValueError(f"live state {live!r}: one of {', '.join(LIVE)}")
    before = shown_state(visit)
    visit.live, visit.live_until = (live, until) if live else (None, None)
    _audit_state(s, visit, before, actor, None)
    s.flush()


def has_session(s: Session, visit: Visit) -> bool:
    """Whether the visit holds a session the doctor can play (a recording, sent or made)."""
    return s.scalar(sa.select(Recording.id).where(Recording.visit_id == visit.id,
                                                  Recording.kind == "recording").limit(1)) is not None


def session_stored(s: Session, visit: Visit, *, actor: str) -> None:
    """A session was stored: a waiting visit is ready (one processing stays so until its
    jobs end, then jobs.py settles it)."""
    if visit.state == "waiting":
        set_state(s, visit, "ready", actor=actor)


def _audit_state(s: Session, visit: Visit, before: str, actor: str, address: str | None) -> None:
    after = shown_state(visit)
    if after != before:
        audit.record(s, actor, "visit_state", patient_id=visit.patient_id, visit_id=visit.id,
                     address=address, detail={"from": before, "to": after})


def close_visit(s: Session, visit: Visit, *, actor: str, address: str | None = None) -> None:
    """Close the visit: its invitations and devices are revoked, it takes nothing more."""
    if visit.state == "closed":
        return
    now = utcnow()
    s.execute(sa.update(Invitation).where(Invitation.visit_id == visit.id,
                                          Invitation.revoked_at.is_(None)).values(revoked_at=now))
    s.execute(sa.update(Device).where(Device.visit_id == visit.id,
                                      Device.revoked_at.is_(None)).values(revoked_at=now))
    audit.record(s, actor, "close_visit", patient_id=visit.patient_id, visit_id=visit.id,
                 address=address, detail={"from": shown_state(visit)})
    visit.state, visit.closed_at = "closed", now
    visit.live = visit.live_until = None
    s.flush()


def _open(visit: Visit) -> None:
    if visit.state == "closed":
        raise Refusal(f"visit {visit.id} is closed: it takes nothing more", 409)


def add_recording(s: Session, visit: Visit, kind: str, source: str, object_key: str, sha256: str,
                  size: int, duration_s: float | None = None, parent_id: str | None = None, *,
                  actor: str, address: str | None = None) -> Recording:
    """Keep one stored object of the visit (every one is kept, none replaced). parent_id:
    the visit's recording this one was derived from."""
    _open(visit)
    if kind not in RECORDING_KINDS:
        raise Refusal(f"recording kind {kind!r}: one of {', '.join(RECORDING_KINDS)}", 400)
    if source not in SOURCES:
        raise Refusal(f"recording source {source!r}: one of {', '.join(SOURCES)}", 400)
    if not _SHA256.fullmatch(sha256) or size < 0 or not 0 < len(object_key) <= 128:
        raise Refusal(f"recording {object_key!r}: needs a lowercase hex SHA-256, a size >= 0 "
                      "and an object key of 1 to 128 characters", 400)
    if duration_s is not None and not duration_s >= 0:
        raise Refusal(f"recording duration {duration_s}: 0 or more seconds", 400)
    if parent_id is not None and s.scalar(sa.select(Recording.id).where(
            Recording.id == parent_id, Recording.visit_id == visit.id)) is None:
        raise Refusal(f"recording {parent_id}: no such recording in visit {visit.id}", 400)
    r = Recording(visit_id=visit.id, kind=kind, source=source, object_key=object_key,
                  sha256=sha256, size=size, duration_s=duration_s, parent_id=parent_id)
    s.add(r)
    s.flush()
    audit.record(s, actor, "add_recording", patient_id=visit.patient_id, visit_id=visit.id,
                 recording_id=r.id, address=address,
                 detail={"kind": kind, "source": source, "size": size})
    return r


def list_recordings(s: Session, visit: Visit, *, actor: str,
                    address: str | None = None) -> list[Recording]:
    """The visit's recordings, oldest first."""
    audit.record(s, actor, "list_recordings", patient_id=visit.patient_id, visit_id=visit.id,
                 address=address)
    return list(s.scalars(sa.select(Recording).where(Recording.visit_id == visit.id)
                          .order_by(Recording.created_at, Recording.id)))


def open_recording(s: Session, recording: Recording, purpose: str, *, actor: str,
                   address: str | None = None) -> None:
    """Audit that a recording is about to be served. purpose: "view" or "download"."""
    if purpose not in ("view", "download"):
        raise ValueError(f"purpose {purpose!r}: view or download")
    patient_id = s.scalar(sa.select(Visit.patient_id).where(Visit.id == recording.visit_id))
    audit.record(s, actor, f"{purpose}_recording", patient_id=patient_id,
                 visit_id=recording.visit_id, recording_id=recording.id, address=address)


def add_note(s: Session, sealer: Sealer, visit: Visit, author: Clinician, body: str, *,
             recording_id: str | None = None, t_us: int | None = None, t_end_us: int | None = None,
             address: str | None = None) -> NoteView:
    """A sealed free-text note on the visit, or on a moment of one of its recordings."""
    text = _text(body, "note", MAX_NOTE)
    if recording_id is not None and s.scalar(sa.select(Recording.id).where(
            Recording.id == recording_id, Recording.visit_id == visit.id)) is None:
        raise Refusal(f"recording {recording_id}: no such recording in visit {visit.id}", 400)
    if (t_us is None and t_end_us is not None) or (t_end_us is not None and t_end_us < (t_us or 0)):
        raise Refusal(f"note time {t_us}..{t_end_us}: an end needs a start before it", 400)
    n = Note(visit_id=visit.id, recording_id=recording_id, t_us=t_us, t_end_us=t_end_us,
             author_id=author.id, body_sealed=sealer.seal_text(text, NOTE))
    s.add(n)
    s.flush()
    audit.record(s, clinician_actor(author), "add_note", patient_id=visit.patient_id, visit_id=visit.id,
                 recording_id=recording_id, address=address, detail={"note": n.id})
    return NoteView(n.id, n.visit_id, n.recording_id, n.t_us, n.t_end_us, n.author_id, text or "",
                    n.created_at)


def list_notes(s: Session, sealer: Sealer, visit: Visit, *, actor: str,
               address: str | None = None) -> list[NoteView]:
    """The visit's notes, oldest first, opened."""
    audit.record(s, actor, "list_notes", patient_id=visit.patient_id, visit_id=visit.id,
                 address=address)
    notes = s.scalars(sa.select(Note).where(Note.visit_id == visit.id).order_by(Note.created_at, Note.id))
    return [NoteView(n.id, n.visit_id, n.recording_id, n.t_us, n.t_end_us, n.author_id,
                     sealer.open_text(n.body_sealed, NOTE) or "", n.created_at) for n in notes]
