"""The clinic's retention: recordings older than its setting are deleted, objects and rows,
each deletion audited; younger ones stay."""

from __future__ import annotations

from datetime import timedelta

import sqlalchemy as sa

from vrmi.clinic import accounts, audit, schema, visits
from vrmi.clinic.objects import ObjectStore, new_key
from vrmi.clinic.retention import expire
from vrmi.clinic.vault import Sealer


def test_recordings_past_the_retention_are_deleted_and_audited(database, tmp_path):
    objects = ObjectStore(tmp_path / "objects", bytes(32))
    sealer = Sealer(bytes(32))
    with database.session() as s:
        doc = accounts.add_clinician(s, "ada", "Dr Ada", "a long enough password")
        patient = s.get(schema.Patient, visits.create_patient(s, sealer, doc, reference="R1").id)
        visit = visits.create_visit(s, doc, patient.id)
        keys = []
        for age_days in (40, 10):
            key = new_key()
            info = objects.put(key, b"x" * 100)
            r = visits.add_recording(s, visit, "recording", "upload", key, info.sha256, info.size,
                                     actor="system")
            r.created_at = schema.utcnow() - timedelta(days=age_days)
            keys.append(key)
    assert expire(database, objects, days=30) == 1
    assert not objects.exists(keys[0]) and objects.exists(keys[1])
    with database.session() as s:
        assert s.scalars(sa.select(schema.Recording.object_key)).all() == [keys[1]]
        assert s.scalar(sa.select(schema.AuditEvent.action).order_by(schema.AuditEvent.seq.desc())
                        .limit(1)) == "retention_delete"
        assert audit.verify(s).broken_at is None
    assert expire(database, objects, days=30) == 0
