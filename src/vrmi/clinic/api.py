"""The clinicians' routes: sign-in, patients, visits, invitations, watching, recordings.

Every route but sign-in needs the session cookie; every state-changing one also the
X-Vrmi-CSRF header (the value the sign-in answered), so a page elsewhere cannot act with
the cookie. What a clinician may not see answers 404, as what does not exist does.

    POST   /api/signin                   {username, password, totp?} -> {clinician, csrf} + cookie
    POST   /api/signout
    GET    /api/me                       -> {clinician, csrf}
    GET    /api/patients?q=              -> {patients: [...]}, most recent visit first
    POST   /api/patients                 {reference?, name?, birth_date?} -> 201 {patient}
    DELETE /api/patients/ID              the patient, their visits and every stored object
    GET    /api/patients/ID/visits       -> {visits: [... each with recording_list, jobs]}
    POST   /api/patients/ID/visits       {protocol?, invite_hours?} -> 201 {visit, invite, code, qr,
                                                                  expires_at}
    GET    /api/visits/ID                -> {visit, recordings, notices, jobs}
    POST   /api/visits/ID/invite         a new link, code and qr; the old ones stop working
    POST   /api/visits/ID/close
    POST   /api/visits/ID/watch          -> {token}: the relay's doctor token, ends with the session
    GET    /api/recordings/ID[?view=1]   the stored bytes, streamed; one Range (206) for a player
                                         that seeks; audited once per web session (see recording)
    GET    /api/recordings/ID/measures   -> {recording_id, measures: [{kind, value, t_us}]} (audited)
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from datetime import date, timedelta
from typing import Any

import qrcode
from aiohttp import web

from vrmi.clinic import access as acl
from vrmi.clinic import accounts, audit, invitations, jobs, measurements, schema, visits
from vrmi.clinic.http import address, fail, field, in_session, json_body
from vrmi.clinic.objects import Segments
from vrmi.clinic.vault import TamperedError
from vrmi.streaming.rooms import DOCTOR

Routes = list[web.AbstractRouteDef]


def _iso(at) -> str | None:
    return None if at is None else at.isoformat()


def _visit_json(v: schema.Visit, recordings: int | None = None) -> dict[str, Any]:
    return {"id": v.id, "patient_id": v.patient_id, "state": visits.shown_state(v),
            "live": visits.live_state(v), "protocol": v.protocol,
            "created_at": _iso(v.created_at), "closed_at": _iso(v.closed_at),
            **({"recordings": recordings} if recordings is not None else {})}


def _patient_json(p: visits.PatientView) -> dict[str, Any]:
    return {"id": p.id, "reference": p.reference, "name": p.name,
            "birth_date": p.birth_date.isoformat() if p.birth_date else None,
            "created_at": _iso(p.created_at), "last_visit_at": _iso(p.last_visit_at)}


def _recording_json(r: schema.Recording) -> dict[str, Any]:
    return {"id": r.id, "kind": r.kind, "source": r.source, "size": r.size, "sha256": r.sha256,
            "duration_s": r.duration_s, "parent_id": r.parent_id, "created_at": _iso(r.created_at)}


def qr_rows(text: str) -> list[str]:
    """text as a QR code's modules, a string of 0 and 1 a row, no margin: the page draws it
    (made here, so the page loads no QR library and the link goes nowhere else)."""
    qr = qrcode.QRCode(error_correction=qrcode.constants.ERROR_CORRECT_M, border=0)
    qr.add_data(text)
    qr.make(fit=True)
    return ["".join("1" if m else "0" for m in row) for row in qr.get_matrix()]


def media_type(head: bytes) -> str:
    """What a stored object's first bytes say it is, for a browser's <video> or <img>."""
    if head.startswith(b"\x1a\x45\xdf\xa3"):
        return "video/webm"  # EBML: WebM (Matroska), the page's VP9 or VP8
    if head[4:8] == b"ftyp":
        return "video/mp4"
    if head.startswith(b"\xff\xd8\xff"):
        return "image/jpeg"
    return "application/octet-stream"


def byte_range(request: web.Request, size: int) -> tuple[int, int] | None:
    """The one byte range a Range header asks of size bytes, as [start, stop), or None for
    the whole: no Range, or one this route ignores, as RFC 9110 lets a server (several
    ranges, a unit other than bytes, a malformed one). 416 when it starts past the end."""
    try:
        asked = request.http_range
    except ValueError:
        return None
    if asked.start is None and asked.stop is None:
        return None
    start, stop, _ = asked.indices(size)  # a suffix (-N) counted from the end; clamped to it
    if start >= size:
        raise web.HTTPRequestRangeNotSatisfiable(headers={"Content-Range": f"bytes */{size}"})
    return start, stop


class _Opens:
    """When each web session last had its opening of a recording audited: a <video> asks
    for a range at every seek, and an event each would bury the trail in one scrub."""

    MAX = 4096  # sessions times recordings remembered; the oldest forgotten first

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self._at: dict[tuple[str, str, str], float] = {}

    def due(self, key: tuple[str, str, str]) -> bool:
        at = self._at.get(key)
        return at is None or time.monotonic() - at > self.window_s

    def opened(self, key: tuple[str, str, str]) -> None:
        self._at.pop(key, None)
        self._at[key] = time.monotonic()
        while len(self._at) > self.MAX:
            del self._at[next(iter(self._at))]


class _ObjectResponse(web.StreamResponse):
    """Bytes of a stored object written a segment at a time as each is read and decrypted, so
    at most a segment or two is in memory whatever the object's size. aiohttp prepares it
    after the middlewares added their headers, as it does its FileResponse."""

    def __init__(self, server, key: str, segments: Segments, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self._server, self._key, self._segments = server, key, segments

    async def prepare(self, request: web.BaseRequest):
        writer = await super().prepare(request)
        try:
            if request.method != "HEAD":
                while (part := await asyncio.to_thread(next, self._segments, None)) is not None:
                    await self.write(part)
        except TamperedError:
            # The status is sent: cutting the connection short of Content-Length is the
            # one way left to tell the client that what it has is not the whole.
            await self._server.object_tampered(self._key)
            raise ConnectionAbortedError(f"object {self._key} failed its tag while served") from None
        finally:
            with contextlib.suppress(ValueError):  # still running in its thread: cancelled
                self._segments.close()
        await self.write_eof()
        return writer


class ClinicianApi:
    def __init__(self, server) -> None:
        self.server = server
        self.idle_s = server.config.idle_s
        self._opens = _Opens(self.idle_s)

    def routes(self) -> Routes:
        return [web.post("/api/signin", self.signin), web.post("/api/signout", self.signout),
                web.get("/api/me", self.me),
                web.get("/api/patients", self.patients), web.post("/api/patients", self.new_patient),
                web.delete("/api/patients/{id}", self.delete_patient),
                web.get("/api/patients/{id}/visits", self.visits),
                web.post("/api/patients/{id}/visits", self.new_visit),
                web.get("/api/visits/{id}", self.visit),
                web.post("/api/visits/{id}/invite", self.reinvite),
                web.post("/api/visits/{id}/close", self.close),
                web.post("/api/visits/{id}/watch", self.watch),
                web.get("/api/recordings/{id}", self.recording),
                web.get("/api/recordings/{id}/measures", self.measures)]

    # --- who is asking --------------------------------------------------------------------

    async def who(self, request: web.Request) -> tuple[schema.Clinician, str | None]:
        """The signed-in clinician (401 otherwise) and the client's address; a request that
        changes something must carry the session's CSRF value."""
        secret = request.cookies.get(accounts.COOKIE_NAME)
        clinician = await in_session(self.server, lambda s: accounts.check_session(s, secret, self.idle_s))
        if request.method not in ("GET", "HEAD") and not accounts.check_csrf(
                secret or "", request.headers.get("X-Vrmi-CSRF")):
            raise fail(403, "this request lacks the page's X-Vrmi-CSRF value; reload the page")
        return clinician, address(self.server, request)

    def _me_json(self, clinician: schema.Clinician, secret: str) -> dict[str, Any]:
        return {"clinician": {"username": clinician.username, "name": clinician.display_name,
                              "role": clinician.role},
                "csrf": accounts.csrf_token(secret), "idle_s": self.idle_s}

    # --- sign-in ---------------------------------------------------------------------------

    async def signin(self, request: web.Request) -> web.Response:
        body = await json_body(request, self.server.relay.limits)
        username = field(body, "username", max_len=64)
        password = field(body, "password", max_len=accounts.MAX_PASSWORD)
        totp = field(body, "totp", required=False, max_len=16)
        sealer, where = self.server.clinic.sealer, address(self.server, request) or "unknown"
        secret, clinician = await in_session(
            self.server, lambda s: accounts.sign_in(s, username, password, totp, where, sealer))
        response = web.json_response(self._me_json(clinician, secret))
        # HttpOnly: no script reads it; Strict: no other site's page sends it.
        response.set_cookie(accounts.COOKIE_NAME, secret, httponly=True, secure=True,
                            samesite="Strict", path="/")
        return response

    async def signout(self, request: web.Request) -> web.Response:
        await self.who(request)
        secret = request.cookies.get(accounts.COOKIE_NAME)
        await in_session(self.server, lambda s: accounts.sign_out(s, secret))
        response = web.json_response({"signed_out": True})
        response.del_cookie(accounts.COOKIE_NAME, path="/")
        return response

    async def me(self, request: web.Request) -> web.Response:
        clinician, _ = await self.who(request)
        return web.json_response(self._me_json(clinician, request.cookies[accounts.COOKIE_NAME]))

    # --- patients --------------------------------------------------------------------------

    async def patients(self, request: web.Request) -> web.Response:
        clinician, where = await self.who(request)
        q = request.query.get("q", "").strip()[:64] or None
        found = await in_session(self.server, lambda s: visits.list_patients(
            s, self.server.clinic.sealer, clinician, search=q, address=where))
        return web.json_response({"patients": [_patient_json(p) for p in found]})

    async def new_patient(self, request: web.Request) -> web.Response:
        clinician, where = await self.who(request)
        body = await json_body(request, self.server.relay.limits)
        born = field(body, "birth_date", required=False, max_len=10)
        try:
            birth = date.fromisoformat(born) if born else None
        except ValueError:
            raise fail(400, "birth_date: expected YYYY-MM-DD") from None
        reference = field(body, "reference", required=False, max_len=64)
        name = field(body, "name", required=False)
        p = await in_session(self.server, lambda s: visits.create_patient(
            s, self.server.clinic.sealer, clinician, reference=reference, name=name, birth_date=birth,
            address=where))
        return web.json_response({"patient": _patient_json(p)}, status=201)

    async def delete_patient(self, request: web.Request) -> web.Response:
        clinician, where = await self.who(request)
        pid = request.match_info["id"]
        keys = await in_session(self.server,
                                lambda s: visits.delete_patient(s, clinician, pid, address=where))
        for key in keys:  # the records are gone already: an object left behind is unreachable
            self.server.clinic.objects.delete(key)
        return web.json_response({"deleted": pid, "objects": len(keys)})

    # --- visits ----------------------------------------------------------------------------

    async def visits(self, request: web.Request) -> web.Response:
        clinician, where = await self.who(request)
        pid = request.match_info["id"]

        def work(s):
            vs = visits.list_visits(s, clinician, pid, address=where)
            recs = [visits.list_recordings(s, v, actor=acl.actor(clinician)) for v in vs]
            return [{**_visit_json(v, len(rs)), "recording_list": [_recording_json(r) for r in rs],
                     "jobs": jobs.jobs_json(s, v.id)} for v, rs in zip(vs, recs, strict=True)]

        return web.json_response({"visits": await in_session(self.server, work)})

    async def new_visit(self, request: web.Request) -> web.Response:
        clinician, where = await self.who(request)
        body = await json_body(request, self.server.relay.limits)
        hours = field(body, "invite_hours", (int, float), required=False)
        ttl = self.server.config.invite_ttl_s if hours is None else float(hours) * 3600
        if not 0 < ttl <= 90 * 24 * 3600:
            raise fail(400, "invite_hours: more than 0 and at most 90 days")
        protocol = field(body, "protocol", required=False, max_len=64) or "standard"
        pid = request.match_info["id"]

        def work(s):
            v = visits.create_visit(s, clinician, pid, protocol=protocol, address=where)
            secret, code = invitations.issue_invitation(s, v, ttl, actor=acl.actor(clinician), address=where)
            return v, secret, code

        v, secret, code = await in_session(self.server, work)
        return web.json_response({"visit": _visit_json(v, 0), **self._invitation(secret, code, ttl)},
                                 status=201)

    def _invitation(self, secret: str, code: str, ttl_s: float) -> dict[str, Any]:
        link = self.server.invite_link(secret)
        return {"invite": link, "code": code, "qr": qr_rows(link),
                "expires_at": _iso(schema.utcnow() + timedelta(seconds=ttl_s))}

    async def visit(self, request: web.Request) -> web.Response:
        clinician, where = await self.who(request)
        vid = request.match_info["id"]

        def work(s):
            v = acl.require_visit(s, clinician, vid, address=where)
            recs = visits.list_recordings(s, v, actor=acl.actor(clinician), address=where)
            return {"visit": _visit_json(v, len(recs)), "recordings": [_recording_json(r) for r in recs],
                    "notices": self._notices(s, v.id), "jobs": jobs.jobs_json(s, v.id)}

        return web.json_response(await in_session(self.server, work))

    @staticmethod
    def _notices(s, visit_id: str) -> list[dict[str, Any]]:
        return [{"at": _iso(n.at), "action": n.action, "message": n.message}
                for n in invitations.notices(s, visit_id)]

    async def reinvite(self, request: web.Request) -> web.Response:
        clinician, where = await self.who(request)
        vid, ttl = request.match_info["id"], self.server.config.invite_ttl_s

        def work(s):
            v = acl.require_visit(s, clinician, vid, address=where)
            return invitations.issue_invitation(s, v, ttl, actor=acl.actor(clinician), address=where)

        secret, code = await in_session(self.server, work)
        return web.json_response(self._invitation(secret, code, ttl))

    async def close(self, request: web.Request) -> web.Response:
        clinician, where = await self.who(request)
        vid = request.match_info["id"]

        def work(s):
            v = acl.require_visit(s, clinician, vid, address=where)
            visits.close_visit(s, v, actor=acl.actor(clinician), address=where)

        await in_session(self.server, work)
        await self.server.end_room(vid, b"visit closed")
        return web.json_response({"closed": vid})

    async def watch(self, request: web.Request) -> web.Response:
        """A doctor token for the visit's live room, bound to this web session."""
        clinician, where = await self.who(request)
        vid, secret = request.match_info["id"], request.cookies[accounts.COOKIE_NAME]

        def work(s):
            v = acl.require_visit(s, clinician, vid, address=where)
            audit.record(s, acl.actor(clinician), "watch", patient_id=v.patient_id, visit_id=v.id,
                         address=where)
            return _visit_json(v), self._notices(s, v.id)

        visit, notices = await in_session(self.server, work)
        token = self.server.clinic.grants.issue(vid, DOCTOR, self.idle_s * 4,
                                                session_hash=accounts.session_hash(secret))
        return web.json_response({"token": token, "visit": visit, "notices": notices})

    async def _open_recording(self, request: web.Request, purpose: str, then, audit: bool = True):
        """then(session, recording) on the recording the request names, once the clinician is
        known to see it and its opening audited (purpose: "view" or "download"; audit: False for
        a player's later range requests of an opening already in the trail)."""
        clinician, where = await self.who(request)
        rid = request.match_info["id"]

        def work(s):
            r = acl.require_recording(s, clinician, rid, address=where)
            if audit:
                visits.open_recording(s, r, purpose, actor=acl.actor(clinician), address=where)
            return then(s, r)

        return await in_session(self.server, work)

    async def recording(self, request: web.Request) -> web.StreamResponse:
        """A recording's stored bytes, streamed; a Range of one span is answered 206, so the
        page's <video> seeks without the whole. ?view=1: shown in the page (audited "view",
        inline), else a download. Audited when a web session first opens it, then again only
        after the idle time: not at each of a player's range requests."""
        rid = request.match_info["id"]
        purpose = "view" if request.query.get("view") == "1" else "download"
        opening = (accounts.session_hash(request.cookies.get(accounts.COOKIE_NAME, "")), rid, purpose)
        due = self._opens.due(opening)
        key, sha256 = await self._open_recording(request, purpose, lambda s, r: (r.object_key, r.sha256),
                                                 audit=due)
        if due:
            self._opens.opened(opening)
        objects = self.server.clinic.objects
        size = await asyncio.to_thread(objects.size, key)
        span = byte_range(request, size)
        start, stop = span or (0, size)
        try:  # the header's tag is checked here, before any answer is sent
            head = b"".join(await asyncio.to_thread(lambda: list(objects.open(key, 0, 12))))
            segments = await asyncio.to_thread(objects.open, key, start, stop)
        except TamperedError as e:
            raise await self.server.object_tampered(key) from e
        disposition = "inline" if purpose == "view" else f'attachment; filename="{rid}"'
        headers = {"Accept-Ranges": "bytes", "Content-Disposition": disposition, "ETag": f'"{sha256}"',
                   **({"Content-Range": f"bytes {start}-{stop - 1}/{size}"} if span else {})}
        response = _ObjectResponse(self.server, key, segments, status=206 if span else 200,
                                   headers=headers)
        response.content_type = media_type(head)
        response.content_length = stop - start
        return response

    async def measures(self, request: web.Request) -> web.Response:
        """The clinical measures stored of one recording (#16), as the side-by-side view shows them."""
        rid, rows = await self._open_recording(
            request, "view", lambda s, r: (r.id, measurements.recording_measures(s, r.id)))
        return web.json_response({"recording_id": rid, "measures": [
            {"kind": kind, "value": value, "t_us": t} for kind, value, t in rows]})
