"""The clinic's records: patients, visits, invitations bound to one device, recordings,
notes, deletion, and the audit export, on SQLite and PostgreSQL."""

from __future__ import annotations

import secrets
from datetime import date, timedelta
from pathlib import Path

import pytest
import sqlalchemy as sa

from vrmi.clinic import access, audit, invitations, visits
from vrmi.clinic.invitations import InvitationError, InvitationUsed
from vrmi.clinic.schema import (
    VISIT_STATES,
    Clinician,
    Device,
    Grant,
    Invitation,
    Job,
    Note,
    PatientShare,
    Recording,
    Visit,
    utcnow,
)
from vrmi.clinic.vault import Sealer
from vrmi.errors import VrmiError

SEALER = Sealer(secrets.token_bytes(32))
SHA = "0123456789abcdef" * 4


def _clinician(s, name: str) -> Clinician:
    c = Clinician(username=f"{name}-{secrets.token_hex(4)}", display_name=name, password_hash="-")
    s.add(c)
    s.flush()
    return c


@pytest.fixture
def visit(database):
    """A clinician and a visit of their patient."""
    with database.session() as s:
        doctor = _clinician(s, "doctor")
        p = visits.create_patient(s, SEALER, doctor, reference="MRN-7")
        v = visits.create_visit(s, doctor, p.id, protocol="rom")
    return doctor, v


def test_an_invitation_binds_one_device_and_a_second_one_is_refused_and_noticed(database, visit):
    doctor, v = visit
    with access.session(database) as s:
        secret, code = invitations.issue_invitation(s, v, 3600, actor=access.actor(doctor))
    assert len(secret) >= 43 and len(code) == 9 and code[4] == "-"
    assert all(ch in invitations.CODE_ALPHABET for ch in code.replace("-", ""))
    with access.session(database) as s:
        credential, joined = invitations.redeem(s, secret, "10.0.0.2")
        assert joined.id == v.id
        assert invitations.device_for(s, credential).visit_id == v.id
        stored = s.scalars(sa.select(Invitation).where(Invitation.visit_id == v.id)).one()
        assert secret not in (stored.token_hash, stored.code_hash) and stored.device_id
    for again in (secret, code.lower().replace("-", " ")):  # the link, then its code
        with pytest.raises(InvitationUsed) as e, access.session(database) as s:
            invitations.redeem(s, again, "192.0.2.66")
        assert e.value.status == 409 and str(e.value) == invitations.USED
    with database.session() as s:
        told = invitations.notices(s, v.id)
        assert [(n.action, n.address) for n in told] == [("invitation_reused", "192.0.2.66")] * 2
        assert "second device" in told[0].message
        assert len(invitations.devices(s, v)) == 1


def test_reissuing_revokes_the_old_secret_and_code_and_expiry_is_kept(database, visit):
    doctor, v = visit
    with access.session(database) as s:
        old_secret, old_code = invitations.issue_invitation(s, v, 3600, actor=access.actor(doctor))
        new_secret, new_code = invitations.issue_invitation(s, v, 3600, actor=access.actor(doctor))
    for old in (old_secret, old_code):
        with pytest.raises(InvitationError, match="replaced or withdrawn") as e, \
                access.session(database) as s:
            invitations.redeem(s, old, "10.0.0.3")
        assert e.value.status == 403
    with access.session(database) as s:
        s.execute(sa.update(Invitation).where(Invitation.code_hash == invitations._digest(
            new_code.replace("-", ""))).values(expires_at=utcnow() - timedelta(seconds=1)))
    with pytest.raises(InvitationError, match="expired") as e, access.session(database) as s:
        invitations.redeem(s, new_code, "10.0.0.3")
    assert e.value.status == 401
    for wrong in ("not-a-secret", "ABCD-EFGH", "", "x" * 10_000):
        with pytest.raises(InvitationError, match="no such invitation") as e, \
                access.session(database) as s:
            invitations.redeem(s, wrong, "10.0.0.4")
        assert e.value.status == 401
    with pytest.raises(access.Refusal, match="lifetime"), database.session() as s:
        invitations.issue_invitation(s, v, 0, actor="system")
    with database.session() as s:
        outcomes = s.scalars(sa.select(audit.AuditEvent.outcome).where(
            audit.AuditEvent.action == "redeem_invitation").order_by(audit.AuditEvent.seq)).all()
        assert outcomes == ["revoked", "revoked", "expired"] + ["unknown"] * 4
        assert invitations.notices(s, v.id) == []


def test_a_revoked_device_and_a_closed_visit_open_nothing(database, visit):
    doctor, v = visit
    with access.session(database) as s:
        secret, _ = invitations.issue_invitation(s, v, 60, actor=access.actor(doctor))
        credential, _ = invitations.redeem(s, secret, "10.0.0.2")
        device = invitations.device_for(s, credential)
        s.add(Grant(token_hash="g" * 64, visit_id=v.id, scope="patient",
                    expires_at=utcnow() + timedelta(hours=1), device_id=device.id))
    with access.session(database) as s:
        invitations.revoke_device(s, v, device.id, actor=access.actor(doctor), address="10.0.0.1")
    with pytest.raises(invitations.DeviceRefused, match="withdrawn") as e, access.session(database) as s:
        invitations.device_for(s, credential, "10.0.0.2")
    assert e.value.status == 403
    with pytest.raises(invitations.DeviceRefused) as e, access.session(database) as s:
        invitations.device_for(s, "made-up")
    assert e.value.status == 401
    with database.session() as s:
        assert s.get_one(Grant, "g" * 64).revoked
        assert [n.action for n in invitations.notices(s, v.id)] == ["device_refused"]
        here = s.get_one(Visit, v.id)
        secret, code = invitations.issue_invitation(s, here, 60, actor=access.actor(doctor))
        visits.close_visit(s, here, actor=access.actor(doctor))
    with pytest.raises(InvitationError, match="withdrawn"), access.session(database) as s:
        invitations.redeem(s, code, "10.0.0.2")
    with pytest.raises(access.Refusal, match="closed"), database.session() as s:
        invitations.issue_invitation(s, s.get_one(Visit, v.id), 60, actor="system")


def test_a_visit_moves_only_along_its_transitions(database, visit):
    doctor, v = visit
    assert set(visits.TRANSITIONS) | set(visits.LIVE) == set(VISIT_STATES)
    with database.session() as s:
        v = s.get_one(Visit, v.id)
        for state in ("processing", "waiting", "ready", "processing", "ready"):
            visits.set_state(s, v, state, actor="system")
        with pytest.raises(access.Refusal, match="from ready to waiting") as e:
            visits.set_state(s, v, "waiting", actor="system")
        assert e.value.status == 409
        with pytest.raises(access.Refusal, match="from ready to connected"):
            visits.set_state(s, v, "connected", actor="device:1")  # live: a lease (set_live)
        visits.set_state(s, v, "closed", actor=access.actor(doctor))
        assert v.closed_at is not None
        with pytest.raises(access.Refusal, match="closed"):
            visits.add_recording(s, v, "video", "upload", "obj/late", SHA, 1, actor="device:1")
        steps = s.scalars(sa.select(audit.AuditEvent.detail).where(
            audit.AuditEvent.visit_id == v.id, audit.AuditEvent.action == "visit_state")).all()
        assert [d["to"] for d in steps] == ["processing", "waiting", "ready", "processing", "ready"]


def test_a_live_state_no_server_renews_lapses(database, visit):
    doctor, v = visit
    with database.session() as s:
        v = s.get_one(Visit, v.id)
        now = utcnow()
        visits.set_live(s, v, "recording", now + timedelta(seconds=30), actor="device:1")
        assert visits.shown_state(v, now) == "recording"
        # The server holding the patient crashed: nothing renews the lease, nothing ends it.
        later = now + timedelta(seconds=31)
        assert visits.live_state(v, later) is None and visits.shown_state(v, later) == "waiting"
        visits.set_state(s, v, "processing", actor="system")
        visits.set_live(s, v, "connected", now + timedelta(seconds=30), actor="device:1")
        assert visits.shown_state(v, now) == "processing"  # a job running says more than a presence
        visits.close_visit(s, v, actor="system")
        assert v.live is None and visits.shown_state(v, now) == "closed"
        with pytest.raises(ValueError, match="live state 'ready'"):
            visits.set_live(s, v, "ready", now, actor="device:1")


def test_every_recording_is_kept_and_bad_ones_are_refused(database, visit):
    doctor, v = visit
    with database.session() as s:
        first = visits.add_recording(s, v, "recording", "upload", "obj/1", SHA, 100, 2.5,
                                     actor="device:1", address="10.0.0.2")
        visits.add_recording(s, v, "recording", "live", "obj/2", SHA, 100, actor="device:1")
        visits.add_recording(s, v, "texture", "job", "obj/3", SHA, 7, parent_id=first.id, actor="system")
        for bad, match in ((dict(kind="movie"), "kind"), (dict(sha256="ABC"), "SHA-256"),
                           (dict(source="ftp"), "source"), (dict(parent_id="R-0"), "no such recording")):
            args = dict(kind="video", source="upload", object_key="obj/x", sha256=SHA, size=1) | bad
            with pytest.raises(access.Refusal, match=match):
                visits.add_recording(s, v, actor="device:1", **args)
        kept = visits.list_recordings(s, v, actor=access.actor(doctor))
        assert [(r.object_key, r.kind, r.parent_id) for r in kept] == [
            ("obj/1", "recording", None), ("obj/2", "recording", None), ("obj/3", "texture", first.id)]
        visits.open_recording(s, first, "download", actor=access.actor(doctor), address="10.0.0.1")
        note = visits.add_note(s, SEALER, v, doctor, "  swelling at the PIP joint ",
                               recording_id=first.id, t_us=1_000_000)
        with pytest.raises(access.Refusal, match="an end needs a start"):
            visits.add_note(s, SEALER, v, doctor, "x", t_end_us=5)
        assert [(n.body, n.t_us) for n in visits.list_notes(s, SEALER, v, actor="system")] == [
            ("swelling at the PIP joint", 1_000_000)]
        assert b"swelling" not in s.get_one(Note, note.id).body_sealed


def test_patients_are_listed_most_recent_first_and_searched_by_sealed_name(database):
    with database.session() as s:
        doctor = _clinician(s, "doctor")
        made = [visits.create_patient(s, SEALER, doctor, reference=f"MRN-{i}", name=name,
                                      birth_date=date(1980, 1, i + 1))
                for i, name in enumerate(["Ada Lovelace", "Alan Turing", "Grace Hopper"])]
        visits.create_visit(s, doctor, made[0].id)  # visited last: listed first
    with database.session() as s:
        listed = visits.list_patients(s, SEALER, doctor)
        assert [p.id for p in listed] == [made[0].id, made[2].id, made[1].id]
        assert listed[0].name == "Ada Lovelace" and listed[0].birth_date == date(1980, 1, 1)
        assert listed[0].last_visit_at is not None and listed[1].last_visit_at is None
        assert [p.name for p in visits.list_patients(s, SEALER, doctor, search="HOPP")] == ["Grace Hopper"]
        assert [p.reference for p in visits.list_patients(s, SEALER, doctor, search="mrn-1")] == ["MRN-1"]
        assert [p.id for p in visits.list_patients(s, SEALER, doctor, search=made[1].id[2:])] == [made[1].id]
        assert [p.id for p in visits.list_patients(s, SEALER, doctor, search="a", limit=1, offset=1)] \
            == [made[2].id]
        assert len(visits.list_patients(s, SEALER, doctor, search="  ")) == 3
        assert visits.list_patients(s, SEALER, doctor, search="Babbage") == []
        assert visits.get_patient(s, SEALER, doctor, made[1].id).name == "Alan Turing"
        with pytest.raises(access.Refusal, match="limit"):
            visits.list_patients(s, SEALER, doctor, limit=0)


def _files_bytes(database) -> bytes:
    path = Path(sa.engine.make_url(database.url).database or "")
    return b"".join(p.read_bytes() for p in path.parent.glob(path.name + "*"))


def test_sealed_fields_are_not_plaintext_in_the_database(database):
    with database.session() as s:
        doctor = _clinician(s, "doctor")
        p = visits.create_patient(s, SEALER, doctor, reference="MRN-PLAIN-4821",
                                  name="Zebulon Quattlebaum", birth_date=date(1971, 3, 14))
        visits.add_note(s, SEALER, visits.create_visit(s, doctor, p.id), doctor, "Quattlebaum's thumb")
    with database.engine.connect() as conn:
        if database.sqlite:
            conn.exec_driver_sql("PRAGMA wal_checkpoint(FULL)")
            stored = _files_bytes(database)  # the database file and its write-ahead log
        else:
            stored = b"".join(bytes(v) for row in conn.exec_driver_sql(
                "SELECT name_sealed, birth_date_sealed FROM patients UNION ALL "
                "SELECT body_sealed, NULL FROM notes") for v in row if v is not None)
    assert b"Quattlebaum" not in stored and b"1971-03-14" not in stored
    assert not database.sqlite or b"MRN-PLAIN-4821" in stored  # what is not sealed is found


def test_deleting_a_patient_deletes_all_theirs_and_returns_their_objects(database, visit):
    doctor, v = visit
    with access.session(database) as s:
        other = _clinician(s, "other")
        kept = visits.create_visit(s, doctor, visits.create_patient(s, SEALER, doctor).id)
        visits.add_recording(s, kept, "video", "upload", "obj/kept", SHA, 1, actor="device:9")
        access.share(s, doctor, v.patient_id, other.id)
        r = visits.add_recording(s, v, "recording", "upload", "obj/a", SHA, 1, actor="device:1")
        visits.add_recording(s, v, "model", "job", "obj/b", SHA, 1, parent_id=r.id, actor="system")
        s.add(Job(recording_id=r.id))
        visits.add_note(s, SEALER, v, doctor, "note", recording_id=r.id, t_us=5)
        secret, _ = invitations.issue_invitation(s, v, 60, actor="system")
        invitations.redeem(s, secret, "10.0.0.2")
    with access.session(database) as s:
        assert visits.delete_patient(s, doctor, v.patient_id, "10.0.0.1") == ["obj/a", "obj/b"]
    with database.session() as s:
        for table in (Visit, Recording, Job, Note, Invitation, Device, PatientShare):
            left = s.scalar(sa.select(sa.func.count()).select_from(table))
            assert left == (1 if table in (Visit, Recording) else 0), table.__tablename__
        assert s.scalars(sa.select(Recording.object_key)).all() == ["obj/kept"]
        gone = audit.export_patient(s, v.patient_id)
        assert not gone["patient"]["exists"] and gone["visits"] == []
        assert gone["events"][-1]["action"] == "delete_patient"
        assert gone["events"][-1]["detail"] == {"visits": 1, "recordings": 2}


def test_the_audit_export_lists_who_did_what_to_the_patients_record(database, visit):
    doctor, v = visit
    with access.session(database) as s:
        r = visits.add_recording(s, v, "video", "upload", "obj/v", SHA, 1234, 12.5,
                                 actor="device:4", address="10.0.0.2")
        visits.open_recording(s, r, "view", actor=access.actor(doctor), address="10.0.0.1")
        nosy = _clinician(s, "nosy")
    with pytest.raises(access.AccessDenied), access.session(database) as s:
        access.require_recording(s, nosy, r.id, "203.0.113.5")
    with database.session() as s:
        found = audit.export_patient(s, v.patient_id, SEALER)
        with pytest.raises(VrmiError, match="no such patient"):
            audit.export_patient(s, "P-0000000000000000")
    events = [(e["actor"], e["action"], e["outcome"], e["address"]) for e in found["events"]]
    assert events == [
        (access.actor(doctor), "create_patient", "ok", None),
        (access.actor(doctor), "create_visit", "ok", None),
        ("device:4", "add_recording", "ok", "10.0.0.2"),
        (access.actor(doctor), "view_recording", "ok", "10.0.0.1"),
        (access.actor(nosy), "open_recording", "denied", "203.0.113.5")]
    assert found["people"][access.actor(nosy)]["display_name"] == "nosy"
    assert found["patient"] | {"created_at": None} == {
        "id": v.patient_id, "exists": True, "reference": "MRN-7", "owner": access.actor(doctor),
        "created_at": None, "name": None, "birth_date": None}
    (shown,) = found["visits"]
    assert (shown["id"], shown["protocol"], shown["state"]) == (v.id, "rom", "waiting")
    assert [(x["id"], x["kind"], x["size"], x["sha256"], x["duration_s"]) for x in shown["recordings"]] \
        == [(r.id, "video", 1234, SHA, 12.5)]
    assert all(e["at"].endswith("+00:00") for e in found["events"])


def test_of_two_devices_redeeming_at_once_one_gets_the_visit(database, visit):
    import threading

    doctor, v = visit
    with database.session() as s:
        secret, _ = invitations.issue_invitation(s, v, 60, actor="system")
    start, got = threading.Barrier(2), []

    def device(address: str) -> None:
        start.wait()
        try:
            with access.session(database) as s:
                invitations.redeem(s, secret, address)
            got.append("bound")
        except Exception as e:  # what the loser gets is the point
            got.append(type(e).__name__)

    threads = [threading.Thread(target=device, args=(f"10.0.0.{i}",)) for i in (1, 2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(got) == ["InvitationUsed", "bound"]
