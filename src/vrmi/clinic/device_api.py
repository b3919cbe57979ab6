"""The patient's device's routes, and the doctor's view of a room's blobs.

A device is whoever redeemed the visit's invitation first; its credential (Bearer) opens
that visit only, and nothing of the patient's records but what the page needs to guide them.

    GET  /join                   the patient's page (the invitation's secret stays in the fragment)
    POST /api/join               {invite} or {code} -> {device, visit}; 409 when another device has it
    GET  /api/device/visit       -> {visit}: the clinic, the clinician, the capture protocol,
                                    and its processing jobs: [{state, progress, reason, error}]
    POST /api/device/connect     -> {token}: the relay's patient token for the visit's room
    GET  /api/room/blob/NAME     the newest blob of the room (Bearer: a doctor token; audited)
"""

from __future__ import annotations

from datetime import UTC
from typing import Any

import sqlalchemy as sa
from aiohttp import web

from vrmi.clinic import audit, invitations, jobs, schema, visits
from vrmi.clinic.http import address, bearer_token, fail, field, in_session, json_body
from vrmi.streaming.errors import AuthError
from vrmi.streaming.guard import WrongGuesses
from vrmi.streaming.limits import CODE_FAILURES_PER_MINUTE, CODE_FAILURES_TOTAL_PER_MINUTE
from vrmi.streaming.rooms import DOCTOR, PATIENT
from vrmi.streaming.server import WEB_DIR, bearer, find_node_package, static_files

# What the patient's page is told of each processing job: how far it is and, failed, why, in
# the words the clinician sees too; not its recordings, worker or attempts.
PATIENT_JOB_FIELDS = ("state", "progress", "reason", "error")


def _for_patient(s, v: schema.Visit) -> dict[str, Any]:
    clinician = s.get(schema.Clinician, v.clinician_id)
    clinic = s.get(schema.Setting, "clinic_name")
    # The page's step ids (palm, back, fist, spread, thumb, turn); [] is all, the standard.
    steps = [] if v.protocol == "standard" else v.protocol.split(",")
    return {"id": v.id, "state": v.state, "protocol": steps,
            "clinician": clinician.display_name if clinician else None,
            "clinic": clinic.value.get("name") if clinic else None,
            "jobs": [{k: j[k] for k in PATIENT_JOB_FIELDS} for j in jobs.jobs_json(s, v.id)]}


# The patient's page: its own modules only, MediaPipe's WebAssembly, the camera's blobs.
PATIENT_CSP = ("default-src 'self'; script-src 'self' 'wasm-unsafe-eval'; img-src 'self' blob: data:; "
               "media-src 'self' blob:; connect-src 'self'; style-src 'self'; object-src 'none'; "
               "base-uri 'none'; frame-ancestors 'none'")
# What the page's MediaPipe Hands loads from /mediapipe/ (npm @mediapipe/hands).
MEDIAPIPE = r"/mediapipe/{path:[a-z_]+\.(?:js|binarypb|data|wasm|tflite)}"


class DeviceApi:
    def __init__(self, server) -> None:
        self.server = server
        self._page = (WEB_DIR / "patient" / "index.html").read_bytes()
        self.mediapipe = find_node_package("@mediapipe/hands", "hands.js")
        self.wrong = WrongGuesses(CODE_FAILURES_PER_MINUTE, CODE_FAILURES_TOTAL_PER_MINUTE)

    def routes(self) -> list[web.AbstractRouteDef]:
        static = [web.get(MEDIAPIPE, static_files(self.mediapipe))] if self.mediapipe else []
        return [web.get("/join", self.page), *static, web.post("/api/join", self.join),
                web.get("/api/device/visit", self.visit), web.post("/api/device/connect", self.connect),
                web.get("/api/room/blob/{name}", self.blob)]

    async def page(self, request: web.Request) -> web.Response:
        return web.Response(body=self._page, content_type="text/html",
                            headers={"Content-Security-Policy": PATIENT_CSP})

    async def join(self, request: web.Request) -> web.Response:
        body = await json_body(request, self.server.relay.limits)
        secret = field(body, "invite", required=False) or field(body, "code", required=False, max_len=16)
        if not secret:
            raise fail(400, 'send {"invite": "..."} from the link, or {"code": "ABCD-EFGH"}')
        where, ttl = address(self.server, request), self.server.config.device_ttl_s
        if self.wrong.blocked(where):
            raise fail(429, "too many wrong codes or links; wait a minute", retry_after_s=60)

        def work(s):
            credential, v = invitations.redeem(s, secret, where, device_ttl_s=ttl)
            return credential, _for_patient(s, v)

        try:
            credential, visit = await in_session(self.server, work)
        except web.HTTPUnauthorized:  # an unknown secret or code: a guess, counted
            self.wrong.failed(where)
            raise
        return web.json_response({"device": credential, "visit": visit})

    async def visit(self, request: web.Request) -> web.Response:
        credential, where = bearer_token(request), address(self.server, request)

        def work(s):
            d = invitations.device_for(s, credential or "", where)
            return _for_patient(s, s.get(schema.Visit, d.visit_id))

        return web.json_response({"visit": await in_session(self.server, work)})

    async def connect(self, request: web.Request) -> web.Response:
        credential, where = bearer_token(request), address(self.server, request)

        def work(s):
            d = invitations.device_for(s, credential or "", where)
            v = s.get(schema.Visit, d.visit_id)
            if v.state == "closed":
                raise fail(403, "this visit is closed; ask your clinic for a new link")
            audit.record(s, f"device:{d.id}", "connect", patient_id=v.patient_id, visit_id=v.id,
                         address=where)
            left = d.expires_at.replace(tzinfo=d.expires_at.tzinfo or UTC) - schema.utcnow()
            return d.id, v.id, left.total_seconds()

        device_id, visit_id, ttl = await in_session(self.server, work)
        token = self.server.clinic.grants.issue(visit_id, PATIENT, ttl, device_id=device_id)
        return web.json_response({"token": token, "visit": visit_id})

    async def blob(self, request: web.Request) -> web.Response:
        """The doctor page's blob route, served from the visit's stored objects."""
        name, where = request.match_info["name"], address(self.server, request)
        token = bearer(request)
        try:
            room = self.server.registry.authorize(token, DOCTOR)
        except AuthError as e:
            raise fail(e.status, e.reason) from None

        def work(s):
            r = s.scalars(sa.select(schema.Recording).where(
                schema.Recording.visit_id == room.id, schema.Recording.kind == name)
                .order_by(schema.Recording.created_at.desc()).limit(1)).first()
            if r is None:
                raise fail(404, f"the visit holds no {name}")
            visits.open_recording(s, r, "view", actor=self.server.clinic.grants.holder(s, token),
                                  address=where)
            return r

        r = await in_session(self.server, work)
        return web.Response(body=await self.server.read_object(r.object_key),
                            content_type="application/octet-stream", headers={"ETag": f'"{r.sha256}"'})
