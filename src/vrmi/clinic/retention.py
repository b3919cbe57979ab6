"""The clinic's retention: recordings older than its setting are deleted, objects and rows,
each deletion an audit event. A clinic keeps records as long as its rules say; none by
default (retention_days None keeps everything)."""

from __future__ import annotations

from datetime import timedelta

import sqlalchemy as sa

from vrmi.clinic import audit, schema
from vrmi.clinic.database import Database
from vrmi.clinic.objects import ObjectStore

SWEEP_S = 3600.0


def expire(db: Database, objects: ObjectStore, days: float) -> int:
    """Delete every recording made more than days ago -> how many were deleted."""
    cutoff = schema.utcnow() - timedelta(days=days)
    with db.session() as s:
        old = s.execute(sa.select(schema.Recording.id, schema.Recording.object_key,
                                  schema.Recording.visit_id, schema.Visit.patient_id)
                        .join(schema.Visit, schema.Visit.id == schema.Recording.visit_id)
                        .where(schema.Recording.created_at < cutoff)).all()
        for rid, _, visit_id, patient_id in old:
            audit.record(s, "system", "retention_delete", patient_id=patient_id, visit_id=visit_id,
                         recording_id=rid, detail={"retention_days": days})
        # Derived recordings (parent_id) go with their parent by the foreign key's cascade.
        s.execute(sa.delete(schema.Recording).where(schema.Recording.id.in_([r[0] for r in old])))
    for _, key, _, _ in old:  # the rows are gone: an object left behind is unreachable
        objects.delete(key)
    return len(old)
