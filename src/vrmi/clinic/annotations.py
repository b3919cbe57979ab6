"""Annotations on the hand (#17): a marker a clinician pins to the hand's skin, with a note.

The anchor is a triangle of the hand's mesh and barycentric coordinates in it, so the page
moves the marker with the skin; a time span (capture µs of one recording) when the note is
about a moment. The note is sealed. Every create, edit and delete is audited; a save made
on a stale copy (another clinician saved meanwhile) is refused 409 and changes nothing.

    GET    /api/visits/ID/annotations    -> {annotations: [...]}, oldest first, deleted left out
    POST   /api/visits/ID/annotations    {anchor, colour, body, recording_id?, t_us?, t_end_us?}
                                         -> 201 {annotation}
    PATCH  /api/annotations/ID           {updated_at, anchor?, colour?, body?, t_us?, t_end_us?}
                                         -> {annotation}; 409 {error, annotation: the saved one}
    DELETE /api/annotations/ID           {updated_at} -> {deleted: ID}; 409 as PATCH
"""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from typing import Any

import sqlalchemy as sa
from aiohttp import web
from sqlalchemy.orm import Session

from vrmi.clinic import access as acl
from vrmi.clinic import audit
from vrmi.clinic.http import fail, in_session, json_body
from vrmi.clinic.schema import Annotation, Clinician, Recording, Visit, utcnow
from vrmi.clinic.vault import Sealer

BODY = "annotations.body"  # the sealed note's context (vault.Sealer)
MAX_BODY = 4000
MAX_TRIANGLE = 1 << 24
_COLOUR = re.compile(r"#[0-9a-fA-F]{6}")
_EDITABLE = ("anchor", "colour", "body", "t_us", "t_end_us")


@dataclass(frozen=True)
class AnnotationView:
    """An annotation as the page gets it: its note opened, times as ISO text."""

    id: int
    visit_id: str
    recording_id: str | None
    anchor: dict[str, Any]
    colour: str
    body: str
    t_us: int | None
    t_end_us: int | None
    author_id: int | None
    created_at: str
    updated_at: str


class Stale(acl.Refusal):
    """A save on a copy older than the one stored; `current` is the stored one."""

    def __init__(self, annotation_id: int, current: AnnotationView) -> None:
        at = current.updated_at[11:19]  # HH:MM:SS of the ISO time
        super().__init__(f"annotation {annotation_id} was changed by someone else at {at} UTC "
                         "since you opened it: your text is kept in the page; read theirs, then "
                         "save again", 409)
        self.current = current


def _iso(at: datetime) -> str:
    # SQLite hands back naive datetimes: the clinic writes UTC only.
    return (at if at.tzinfo else at.replace(tzinfo=UTC)).astimezone(UTC).isoformat()


def _view(sealer: Sealer, a: Annotation) -> AnnotationView:
    return AnnotationView(a.id, a.visit_id, a.recording_id, a.anchor, a.colour,
                          sealer.open_text(a.body_sealed, BODY) or "", a.t_us, a.t_end_us,
                          a.author_id, _iso(a.created_at), _iso(a.updated_at))


def check_anchor(anchor: Any) -> dict[str, Any]:
    """{triangle: index, bary: [u, v, w]} (each 0..1, summing to 1), optionally vertices:
    the mesh's vertex count, so the page can tell an anchor made on another model."""
    if not isinstance(anchor, dict) or set(anchor) - {"triangle", "bary", "vertices"}:
        raise acl.Refusal("anchor: expected {triangle, bary, vertices?}", 400)
    tri, bary, vertices = anchor.get("triangle"), anchor.get("bary"), anchor.get("vertices")
    if not isinstance(tri, int) or isinstance(tri, bool) or not 0 <= tri < MAX_TRIANGLE:
        raise acl.Refusal(f"anchor.triangle: a triangle index from 0 to {MAX_TRIANGLE - 1}", 400)
    if (not isinstance(bary, list) or len(bary) != 3
            or not all(isinstance(b, int | float) and not isinstance(b, bool) and math.isfinite(b)
                       and -1e-3 <= b <= 1 + 1e-3 for b in bary)
            or abs(sum(bary) - 1) > 1e-3):
        raise acl.Refusal("anchor.bary: three barycentric coordinates from 0 to 1 summing to 1", 400)
    if vertices is not None and (not isinstance(vertices, int) or isinstance(vertices, bool)
                                 or not 0 < vertices < 3 * MAX_TRIANGLE):
        raise acl.Refusal("anchor.vertices: the mesh's vertex count", 400)
    return {"triangle": tri, "bary": [float(b) for b in bary],
            **({"vertices": vertices} if vertices is not None else {})}


def _check(values: dict[str, Any]) -> dict[str, Any]:
    """The editable fields given, checked; body becomes body_sealed later."""
    out = dict(values)
    if "anchor" in out:
        out["anchor"] = check_anchor(out["anchor"])
    if "colour" in out and not (isinstance(out["colour"], str) and _COLOUR.fullmatch(out["colour"])):
        raise acl.Refusal("colour: #rrggbb", 400)
    if "body" in out and not (isinstance(out["body"], str) and len(out["body"]) <= MAX_BODY):
        raise acl.Refusal(f"body: a note of at most {MAX_BODY} characters", 400)
    for name in ("t_us", "t_end_us"):
        t = out.get(name)
        if t is not None and (not isinstance(t, int) or isinstance(t, bool) or not 0 <= t < 1 << 62):
            raise acl.Refusal(f"{name}: a capture time in microseconds, 0 or more", 400)
    return out


def _check_span(t_us: int | None, t_end_us: int | None) -> None:
    if t_end_us is not None and (t_us is None or t_end_us < t_us):
        raise acl.Refusal(f"time span {t_us}..{t_end_us}: an end needs a start before it", 400)


def _audit(s: Session, clinician: Clinician, action: str, visit: Visit, a: Annotation,
           address: str | None, **detail: Any) -> None:
    audit.record(s, acl.actor(clinician), action, patient_id=visit.patient_id, visit_id=visit.id,
                 recording_id=a.recording_id, address=address, detail={"annotation": a.id, **detail})


def list_annotations(s: Session, sealer: Sealer, visit: Visit, *, actor: str,
                     address: str | None = None) -> list[AnnotationView]:
    """The visit's annotations, oldest first, deleted ones left out."""
    audit.record(s, actor, "list_annotations", patient_id=visit.patient_id, visit_id=visit.id,
                 address=address)
    rows = s.scalars(sa.select(Annotation).where(Annotation.visit_id == visit.id,
                                                 Annotation.deleted_at.is_(None))
                     .order_by(Annotation.created_at, Annotation.id))
    return [_view(sealer, a) for a in rows]


def add_annotation(s: Session, sealer: Sealer, visit: Visit, author: Clinician, values: dict[str, Any],
                   *, recording_id: str | None = None, address: str | None = None) -> AnnotationView:
    """values: anchor, colour, body (required), t_us, t_end_us (optional)."""
    v = _check(values)
    missing = [k for k in ("anchor", "colour", "body") if k not in v]
    if missing:
        raise acl.Refusal(f"annotation: {', '.join(missing)} missing", 400)
    _check_span(v.get("t_us"), v.get("t_end_us"))
    if recording_id is not None and s.scalar(sa.select(Recording.id).where(
            Recording.id == recording_id, Recording.visit_id == visit.id)) is None:
        raise acl.Refusal(f"recording {recording_id}: no such recording in visit {visit.id}", 400)
    a = Annotation(visit_id=visit.id, recording_id=recording_id, anchor=v["anchor"], colour=v["colour"],
                   body_sealed=sealer.seal_text(v["body"], BODY), t_us=v.get("t_us"),
                   t_end_us=v.get("t_end_us"), author_id=author.id)
    s.add(a)
    s.flush()
    _audit(s, author, "add_annotation", visit, a, address)
    return _view(sealer, a)


def require_annotation(s: Session, clinician: Clinician, annotation_id: str,
                       address: str | None = None) -> tuple[Annotation, Visit]:
    """The annotation (not deleted) and its visit, or 404 as if it did not exist."""
    a = s.get(Annotation, int(annotation_id)) if annotation_id.isdigit() and len(annotation_id) < 12 else None
    if a is None or a.deleted_at is not None:
        raise acl.AccessDenied(f"annotation {annotation_id[:12]}: not found", 404, event=dict(
            actor=acl.actor(clinician), action="open_annotation", outcome="denied", address=address))
    try:
        return a, acl.require_visit(s, clinician, a.visit_id, address)
    except acl.AccessDenied as e:  # the visit's id is not the answer to an annotation's
        raise acl.AccessDenied(f"annotation {a.id}: not found", 404, event=e.event) from None


def _stored_as(s: Session, a: Annotation, seen: str, values: dict[str, Any]) -> bool:
    """UPDATE the row only where it is still the copy the client saw -> whether it was."""
    if _iso(a.updated_at) != seen:
        return False
    return acl.changed(s, sa.update(Annotation).where(
        Annotation.id == a.id, Annotation.updated_at == a.updated_at).values(**values)) == 1


def edit_annotation(s: Session, sealer: Sealer, clinician: Clinician, annotation_id: str, seen: str,
                    values: dict[str, Any], *, address: str | None = None) -> AnnotationView:
    """Change an annotation saved as of `seen` (its updated_at as the client got it); Stale
    (409, nothing changed) when it was saved again since."""
    a, visit = require_annotation(s, clinician, annotation_id, address)
    v = _check({k: values[k] for k in _EDITABLE if k in values})
    _check_span(v.get("t_us", a.t_us), v.get("t_end_us", a.t_end_us))
    row = {("body_sealed" if k == "body" else k): (sealer.seal_text(x, BODY) if k == "body" else x)
           for k, x in v.items()}
    if not _stored_as(s, a, seen, {**row, "updated_at": utcnow()}):
        _audit(s, clinician, "edit_annotation_stale", visit, a, address)
        raise Stale(a.id, _view(sealer, a))
    s.expire(a)
    _audit(s, clinician, "edit_annotation", visit, a, address, fields=sorted(v))
    return _view(sealer, a)


def delete_annotation(s: Session, sealer: Sealer, clinician: Clinician, annotation_id: str, seen: str, *,
                      address: str | None = None) -> int:
    """Mark deleted (kept for the audit trail's sake, never shown); Stale as edit_annotation."""
    a, visit = require_annotation(s, clinician, annotation_id, address)
    now = utcnow()
    if not _stored_as(s, a, seen, {"deleted_at": now, "updated_at": now}):
        _audit(s, clinician, "delete_annotation_stale", visit, a, address)
        raise Stale(a.id, _view(sealer, a))
    _audit(s, clinician, "delete_annotation", visit, a, address)
    return a.id


class AnnotationApi:
    """The routes above; who is asking is ClinicianApi's check (cookie, CSRF)."""

    def __init__(self, server) -> None:
        from vrmi.clinic.api import ClinicianApi

        self.server = server
        self.who = ClinicianApi(server).who

    def routes(self) -> list[web.AbstractRouteDef]:
        return [web.get("/api/visits/{id}/annotations", self.list),
                web.post("/api/visits/{id}/annotations", self.add),
                web.patch("/api/annotations/{id}", self.edit),
                web.delete("/api/annotations/{id}", self.delete)]

    async def list(self, request: web.Request) -> web.Response:
        clinician, where = await self.who(request)
        sealer, vid = self.server.clinic.sealer, request.match_info["id"]

        def work(s):
            visit = acl.require_visit(s, clinician, vid, where)
            return list_annotations(s, sealer, visit, actor=acl.actor(clinician), address=where)

        return web.json_response({"annotations": [asdict(a) for a in await in_session(self.server, work)]})

    async def add(self, request: web.Request) -> web.Response:
        clinician, where = await self.who(request)
        body = await json_body(request, self.server.relay.limits)
        sealer, vid = self.server.clinic.sealer, request.match_info["id"]
        rid = body.get("recording_id")
        if rid is not None and not isinstance(rid, str):
            raise fail(400, "recording_id: expected text")

        def work(s):
            visit = acl.require_visit(s, clinician, vid, where)
            return add_annotation(s, sealer, visit, clinician, {k: body[k] for k in _EDITABLE if k in body},
                                  recording_id=rid, address=where)

        return web.json_response({"annotation": asdict(await in_session(self.server, work))}, status=201)

    async def _saved(self, request: web.Request, change) -> web.Response:
        """Runs change(s, clinician, seen, body, where); a Stale answers 409 with the stored copy."""
        clinician, where = await self.who(request)
        body = await json_body(request, self.server.relay.limits)
        seen = body.get("updated_at")
        if not isinstance(seen, str):
            raise fail(400, "updated_at: the annotation's updated_at as you got it (text)")
        stale: list[Stale] = []

        def work(s):
            try:
                return change(s, clinician, seen, body, where)
            except Stale as e:  # kept: the stale save's audit event commits
                stale.append(e)
                return None

        result = await in_session(self.server, work)
        if stale:
            return web.json_response({"error": str(stale[0]), "annotation": asdict(stale[0].current)},
                                     status=409)
        return web.json_response(result)

    async def edit(self, request: web.Request) -> web.Response:
        sealer, aid = self.server.clinic.sealer, request.match_info["id"]
        return await self._saved(request, lambda s, c, seen, body, where: {"annotation": asdict(
            edit_annotation(s, sealer, c, aid, seen, body, address=where))})

    async def delete(self, request: web.Request) -> web.Response:
        sealer, aid = self.server.clinic.sealer, request.match_info["id"]
        return await self._saved(request, lambda s, c, seen, body, where: {"deleted": delete_annotation(
            s, sealer, c, aid, seen, address=where)})
