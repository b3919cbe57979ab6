"""The audit trail's chain: appended in order, and any change afterwards is found."""

from __future__ import annotations

import sqlalchemy as sa

from vrmi.clinic import audit
from vrmi.clinic.schema import AuditEvent


def test_the_chain_verifies_and_a_changed_or_removed_event_breaks_it(database):
    with database.session() as s:
        for i in range(5):
            audit.record(s, f"clinician:{i}", "view_recording", patient_id="P-1",
                         address="10.0.0.1", detail={"n": i})
    with database.session() as s:
        assert audit.verify(s) == audit.Verdict(5, None)
        s.execute(sa.update(AuditEvent).where(AuditEvent.seq == 3).values(actor="clinician:9"))
    with database.session() as s:
        v = audit.verify(s)
        assert (v.events, v.broken_at) == (2, 3) and "changed" in v.reason
        s.execute(sa.delete(AuditEvent).where(AuditEvent.seq == 3))
    with database.session() as s:
        v = audit.verify(s)
        assert (v.broken_at, v.reason) == (3, "event 3 is missing")
