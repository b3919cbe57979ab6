"""A recording's clinical measures kept with its visit (#16): one Measurement row per measure,
so the trend of one joint across visits is one query.

Kinds: "rom:<angle>" (e.g. rom:index_pip_flexion; t_us the time of its maximum), "tam:<finger>",
"tremor:<fingertip>", "tapping", "span", "opposition", "dimensions"; the value is the measure
as measures.json has it (docs/measures.md), the tremor spectrum left out.
"""

from __future__ import annotations

from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session

from vrmi.clinic import audit
from vrmi.clinic.access import Refusal
from vrmi.clinic.schema import Measurement, Recording, Visit

_SINGLE = ("tapping", "span", "opposition", "dimensions")
_PER_KEY = ("rom", "tam", "tremor")


def _rows(measures: dict) -> list[tuple[str, dict[str, Any], int | None]]:
    """(kind, value, t_us) per measure of one measures.json document."""
    rows: list[tuple[str, dict[str, Any], int | None]] = []
    for group in _PER_KEY:
        for key, value in measures[group].items():
            value = {k: v for k, v in value.items() if k != "spectrum"}
            t = value.get("max_time_s") if group == "rom" else None
            rows.append((f"{group}:{key}", value, None if t is None else round(t * 1e6)))
    rows += [(kind, measures[kind], None) for kind in _SINGLE]
    return rows


def store_measures(s: Session, visit: Visit, recording_id: str, measures: dict, actor: str, *,
                   address: str | None = None) -> list[Measurement]:
    """Keep measures (measures.json's content, vrmi.pipeline.measure.run_measure's return) of
    one of the visit's recordings, in the caller's transaction, audited as one event."""
    if visit.state == "closed":
        raise Refusal(f"visit {visit.id} is closed: it takes nothing more", 409)
    if s.scalar(sa.select(Recording.id).where(Recording.id == recording_id,
                                              Recording.visit_id == visit.id)) is None:
        raise Refusal(f"recording {recording_id}: no such recording in visit {visit.id}", 400)
    try:
        rows = _rows(measures)
    except (KeyError, AttributeError, TypeError) as e:
        raise Refusal(f"measures of recording {recording_id}: not a measures document ({e})", 400) from None
    out = [Measurement(visit_id=visit.id, recording_id=recording_id, kind=kind, value=value, t_us=t)
           for kind, value, t in rows]
    s.add_all(out)
    s.flush()
    audit.record(s, actor, "store_measures", patient_id=visit.patient_id, visit_id=visit.id,
                 recording_id=recording_id, address=address,
                 detail={"measures": len(out), "format": measures.get("format")})
    return out


def measure_trend(s: Session, patient_id: str, kind: str) -> list[tuple[str, str | None, dict]]:
    """(visit id, recording id, value) of one kind across a patient's visits, oldest first."""
    q = (sa.select(Measurement.visit_id, Measurement.recording_id, Measurement.value)
         .join(Visit, Visit.id == Measurement.visit_id)
         .where(Visit.patient_id == patient_id, Measurement.kind == kind)
         .order_by(Measurement.created_at, Measurement.id))
    return [(v, r, value) for v, r, value in s.execute(q)]


def recording_measures(s: Session, recording_id: str) -> list[tuple[str, dict, int | None]]:
    """(kind, value, t_us) of every measure stored of one recording, in the order stored."""
    q = (sa.select(Measurement.kind, Measurement.value, Measurement.t_us)
         .where(Measurement.recording_id == recording_id).order_by(Measurement.id))
    return [(kind, value, t) for kind, value, t in s.execute(q)]
