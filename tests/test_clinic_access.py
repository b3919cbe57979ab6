"""Who may see what: the access matrix, every role against every operation, on both backends.

CASES is the matrix (the bench counts it): a patient owned by one clinician, shared with a
second, once shared with a third (then unshared), and an admin, each also tried disabled.
"""

from __future__ import annotations

import secrets

import pytest
import sqlalchemy as sa

from vrmi.clinic import access, visits
from vrmi.clinic.schema import AuditEvent, Clinician, Patient
from vrmi.clinic.vault import Sealer

SEALER = Sealer(secrets.token_bytes(32))
ROLES = ("owner", "shared", "unshared", "other", "admin",
         "disabled_owner", "disabled_shared", "disabled_admin")
OPERATIONS = ("patient", "visit", "recording", "list", "create_visit", "share", "unshare", "delete")
# What each role gets: "ok", or the status of the refusal (404: as if it did not exist).
EXPECTED = {
    "owner": dict.fromkeys(OPERATIONS, "ok"),
    "admin": dict.fromkeys(OPERATIONS, "ok"),
    "shared": {**dict.fromkeys(OPERATIONS, "ok"), "share": 403, "unshare": 403, "delete": 403},
    **{role: dict.fromkeys(OPERATIONS, 404) for role in ROLES if role not in ("owner", "admin", "shared")},
}
CASES = [(role, op, EXPECTED[role][op]) for role in ROLES for op in OPERATIONS]


def _clinician(s, name: str, role: str = "clinician") -> Clinician:
    c = Clinician(username=f"{name}-{secrets.token_hex(4)}", display_name=name, role=role,
                  password_hash="-")
    s.add(c)
    s.flush()
    return c


def _world(s) -> dict:
    """One patient with a visit and a recording, and everyone around it."""
    people = {name: _clinician(s, name) for name in ("owner", "shared", "unshared", "other", "third")}
    people["admin"] = _clinician(s, "admin", "admin")
    p = visits.create_patient(s, SEALER, people["owner"], reference="MRN-1")
    v = visits.create_visit(s, people["owner"], p.id)
    r = visits.add_recording(s, v, "recording", "upload", f"obj/{secrets.token_hex(6)}", "a" * 64, 10,
                             actor="device:1")
    access.share(s, people["owner"], p.id, people["shared"].id)
    access.share(s, people["owner"], p.id, people["unshared"].id)
    access.unshare(s, people["owner"], p.id, people["unshared"].id)
    return {"people": people, "patient": p.id, "visit": v.id, "recording": r.id}


def _act(s, who: Clinician, op: str, w: dict) -> None:
    p, third = w["patient"], w["people"]["third"]
    if op == "patient":
        access.require_patient(s, who, p, "10.0.0.9")
    elif op == "visit":
        access.require_visit(s, who, w["visit"], "10.0.0.9")
    elif op == "recording":
        access.require_recording(s, who, w["recording"], "10.0.0.9")
    elif op == "list":
        if p not in {v.id for v in visits.list_patients(s, SEALER, who)}:
            raise access.AccessDenied("not listed", 404)
    elif op == "create_visit":
        visits.create_visit(s, who, p, address="10.0.0.9")
    elif op == "share":
        assert access.share(s, who, p, third.id, "10.0.0.9")
    elif op == "unshare":
        assert access.unshare(s, who, p, w["people"]["shared"].id, "10.0.0.9")
    elif op == "delete":
        assert visits.delete_patient(s, who, p, "10.0.0.9")


def _outcome(database, role: str, op: str) -> tuple[object, int]:
    """-> (what the role got, how many refusals were audited for it)."""
    with database.session() as s:
        w = _world(s)
        who = w["people"][role.removeprefix("disabled_")]
        who.disabled = role.startswith("disabled_")
    try:
        with access.session(database) as s:
            _act(s, s.merge(who), op, w)
        got: object = "ok"
    except access.Refusal as e:
        got = e.status
    with database.session() as s:
        denied = s.scalar(sa.select(sa.func.count()).select_from(AuditEvent).where(
            AuditEvent.actor == access.actor(who), AuditEvent.outcome == "denied"))
    return got, denied or 0


def test_the_access_matrix(database):
    wrong = []
    for role, op, expected in CASES:
        got, denied = _outcome(database, role, op)
        # Every refusal but an absence from a list leaves an audit event.
        audited = denied == (0 if expected == "ok" or op == "list" else 1)
        if got != expected or not audited:
            wrong.append(f"{role} {op}: got {got}, expected {expected}; {denied} denials audited")
    assert not wrong, "\n".join(wrong)
    assert len(CASES) == len(ROLES) * len(OPERATIONS) == 64


def test_a_record_one_may_not_see_reads_as_one_that_does_not_exist(database):
    with database.session() as s:
        w = _world(s)
        other = w["people"]["other"]
    answers = []
    for patient_id in (w["patient"], "P-0000000000000000", "x" * 300, "'; drop table patients"):
        with pytest.raises(access.AccessDenied) as e, access.session(database) as s:
            access.require_patient(s, other, patient_id)
        answers.append((e.value.status, str(e.value).replace(patient_id, "ID")))
    assert answers[0] == answers[1] == (404, "patient ID: not found")
    assert answers[2] == answers[3] == (404, "patient (not an id): not found")
    for require, record_id in ((access.require_visit, "V-0000000000000000"),
                               (access.require_recording, w["recording"])):
        with pytest.raises(access.AccessDenied, match="not found"), access.session(database) as s:
            require(s, other, record_id)
    with database.session() as s:
        assert not access.can_see_patient(s, other, w["patient"])
        assert access.can_see_patient(s, w["people"]["shared"], w["patient"])
        assert access.shared_with(s, w["people"]["owner"], w["patient"]) == [w["people"]["shared"].id]
        # The refused look at the visible patient's recording is in that patient's events.
        events = s.scalars(sa.select(AuditEvent).where(AuditEvent.patient_id == w["patient"],
                                                       AuditEvent.outcome == "denied")).all()
        assert {e.action for e in events} == {"open_patient", "open_recording"}
        assert all(e.actor == access.actor(other) for e in events)


def test_sharing_needs_an_active_account_and_is_audited(database):
    with database.session() as s:
        w = _world(s)
        owner, gone = w["people"]["owner"], _clinician(s, "gone")
        gone.disabled = True
    for target in (gone.id, 10_000_000):
        with pytest.raises(access.Refusal, match="no such active account"), database.session() as s:
            access.share(s, owner, w["patient"], target)
    with database.session() as s:
        assert not access.share(s, owner, w["patient"], owner.id)  # the owner sees it anyway
        assert not access.unshare(s, owner, w["patient"], w["people"]["other"].id)
        shares = s.scalars(sa.select(AuditEvent.action).where(
            AuditEvent.patient_id == w["patient"], AuditEvent.action.like("%share%"))
            .order_by(AuditEvent.seq)).all()
        assert shares == ["share_patient", "share_patient", "unshare_patient"]
        assert s.get(Patient, w["patient"]) is not None
