"""The patient's device's routes, and the doctor's view of a room's blobs.

A device is whoever redeemed the visit's invitation first; its credential (Bearer) opens
that visit only, and nothing of the patient's records but what the page needs to guide them.

    GET  /join                   the patient's page (the invitation's secret stays in the fragment)
    POST /api/join               {invite} or {code} -> {device, visit}; 409 when another device has it
    GET  /api/device/visit       -> {visit}: the clinic, the clinician, the capture protocol,
                                    its processing jobs: [{state, progress, reason, error}],
                                    and received: the SHA-256 of each upload the clinic holds whole
    POST /api/device/connect     -> {token}: the relay's patient token for the visit's room
    POST /api/device/card        multipart: photo (JPEG of the hand flat beside a bank card),
                                 hand (JSON, its 21 landmarks [x, y] as fractions of the photo)
                                 -> {found: true, hand_length_mm} or {found: false, reason}
    GET  /api/room/blob/NAME     the newest blob of the room (Bearer: a doctor token; audited)
"""

from __future__ import annotations

import asyncio
import json
from datetime import UTC
from typing import Any

import cv2
import numpy as np
import sqlalchemy as sa
from aiohttp import BodyPartReader, web

from vrmi.capture import card
from vrmi.clinic import audit, invitations, jobs, schema, visits
from vrmi.clinic.http import address, bearer_token, fail, field, in_session, json_body
from vrmi.errors import VrmiError
from vrmi.hand import check_hand_length_mm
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
            "jobs": [{k: j[k] for k in PATIENT_JOB_FIELDS} for j in jobs.jobs_json(s, v.id)],
            # What the clinic holds whole of what this visit sent, by the SHA-256 the page
            # computed of each item: the page says "received" only of what is listed here.
            "received": sorted(s.scalars(sa.select(schema.Upload.sha256).where(
                schema.Upload.visit_id == v.id, schema.Upload.sha256.is_not(None))))}


# The patient's page: its own modules only, MediaPipe's WebAssembly, the camera's blobs.
PATIENT_CSP = ("default-src 'self'; script-src 'self' 'wasm-unsafe-eval'; img-src 'self' blob: data:; "
               "media-src 'self' blob:; connect-src 'self'; style-src 'self'; object-src 'none'; "
               "base-uri 'none'; frame-ancestors 'none'")
# What the page's MediaPipe Hands loads from /mediapipe/ (npm @mediapipe/hands).
MEDIAPIPE = r"/mediapipe/{path:[a-z_]+\.(?:js|binarypb|data|wasm|tflite)}"


MAX_CARD_PHOTO = 16 << 20  # bytes: a phone's full-size JPEG is under 10 MB
MAX_CARD_PIXELS = 50_000_000  # decoded, 150 MB: a 50-megapixel camera's, and no bomb's
CARD_BODY_S = 60.0  # the whole multipart body, from a phone on a slow uplink
_PARTS = {"photo": MAX_CARD_PHOTO, "hand": 4096}


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's frame header, read before any pixel is decoded; None
    when data is not a JPEG."""
    if not data.startswith(b"\xff\xd8"):
        return None
    i = 2
    while i + 9 <= len(data) and data[i] == 0xFF:
        marker, length = data[i + 1], int.from_bytes(data[i + 2:i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # a start of frame
            return int.from_bytes(data[i + 7:i + 9], "big"), int.from_bytes(data[i + 5:i + 7], "big")
        i += 2 + length
    return None


def _landmarks(raw: bytes) -> np.ndarray:
    """The hand part: 21 [x, y] fractions of the photo's width and height -> (21, 2)."""
    try:
        hand = np.array(json.loads(raw), dtype=np.float64)
    except (ValueError, TypeError):
        hand = np.zeros(0)
    if hand.shape != (21, 2) or not np.isfinite(hand).all() or np.abs(hand - 0.5).max() > 1:
        raise fail(400, "hand: the 21 landmarks as [x, y] fractions of the photo's size")
    return hand


async def card_photo(request: web.Request) -> tuple[bytes, np.ndarray]:
    """The card route's body: the photo's bytes (a JPEG of a size to decode) and the hand."""
    try:
        reader = await request.multipart()
    except (AssertionError, ValueError, KeyError):
        raise fail(400, "send multipart/form-data with a photo and a hand part") from None
    parts: dict[str, bytes] = {}
    try:
        async with asyncio.timeout(CARD_BODY_S):
            while (part := await reader.next()) is not None:
                if not isinstance(part, BodyPartReader) or part.name not in _PARTS:
                    raise fail(400, f"unknown part {getattr(part, 'name', None)!r}: photo and hand")
                data = bytearray()
                while chunk := await part.read_chunk():
                    data += chunk
                    if len(data) > _PARTS[part.name]:
                        raise fail(413, f"the {part.name} is over {_PARTS[part.name] >> 10} KiB")
                parts[part.name] = bytes(data)
    except TimeoutError:
        raise fail(400, "the photo came too slowly") from None
    if set(parts) != set(_PARTS):
        raise fail(400, "send a photo and a hand part")
    size = jpeg_size(parts["photo"])
    if size is None:
        raise fail(415, "the photo is not a JPEG")
    if size[0] * size[1] > MAX_CARD_PIXELS:
        raise fail(413, f"the photo is {size[0]}x{size[1]}: more than {MAX_CARD_PIXELS // 10**6} "
                        f"megapixels")
    return parts["photo"], _landmarks(parts["hand"])


def measure_card(photo: bytes, hand: np.ndarray) -> dict[str, Any]:
    """The photo's card and the hand's length from it -> {found: True, hand_length_mm} or
    {found: False, reason: "no_card" (none seen) or "not_a_hand_length" (a card-shaped
    thing, but the length it gives is no hand's)}."""
    image = cv2.imdecode(np.frombuffer(photo, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise fail(415, "the photo could not be read as a JPEG")
    found = card.find_card(image)
    if found is None:
        return {"found": False, "reason": "no_card"}
    mm = card.hand_length_mm(hand * (image.shape[1], image.shape[0]), found)
    try:
        check_hand_length_mm(mm)
    except VrmiError:
        return {"found": False, "reason": "not_a_hand_length"}
    return {"found": True, "hand_length_mm": round(mm, 1)}


class DeviceApi:
    def __init__(self, server) -> None:
        self.server = server
        self._page = (WEB_DIR / "patient" / "index.html").read_bytes()
        self.mediapipe = find_node_package("@mediapipe/hands", "hands.js")
        self.wrong = WrongGuesses(CODE_FAILURES_PER_MINUTE, CODE_FAILURES_TOTAL_PER_MINUTE)
        self._measuring = asyncio.Semaphore(1)  # one card photo at a time: a core at most

    def routes(self) -> list[web.AbstractRouteDef]:
        static = [web.get(MEDIAPIPE, static_files(self.mediapipe))] if self.mediapipe else []
        return [web.get("/join", self.page), *static, web.post("/api/join", self.join),
                web.get("/api/device/visit", self.visit), web.post("/api/device/connect", self.connect),
                web.post("/api/device/card", self.card),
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

    async def card(self, request: web.Request) -> web.Response:
        """The hand's length from a photo of it beside a bank card (capture.card). The photo
        is measured in memory and not kept; the audit records that it was, and the outcome."""
        credential, where = bearer_token(request), address(self.server, request)

        def device(s):
            d = invitations.device_for(s, credential or "", where)
            return d.id, s.get_one(schema.Visit, d.visit_id).patient_id, d.visit_id

        device_id, patient_id, visit_id = await in_session(self.server, device)
        photo, hand = await card_photo(request)
        async with self._measuring:
            outcome = await asyncio.to_thread(measure_card, photo, hand)

        def work(s):
            audit.record(s, f"device:{device_id}", "card_measured", patient_id=patient_id,
                         visit_id=visit_id, address=where,
                         outcome="ok" if outcome["found"] else "failed",
                         detail={"reason": outcome.get("reason")})

        await in_session(self.server, work)
        return web.json_response(outcome)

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
