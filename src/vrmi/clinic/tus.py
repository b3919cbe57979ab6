"""The patient's page uploads its recording and photos resumably: a tus 1.0.0 endpoint (core,
creation, termination) authorised by the device's credential (#15).

    OPTIONS /api/device/uploads/      Tus-Version, Tus-Extension, Tus-Max-Size
    POST    /api/device/uploads/      Upload-Length, Upload-Metadata (kind, filetype, filename;
                                      a video's hand_length_mm, typed or from the card)
                                      -> 201, Location: /api/device/uploads/ID
    HEAD    /api/device/uploads/ID    Upload-Offset, Upload-Length
    PATCH   /api/device/uploads/ID    application/offset+octet-stream at Upload-Offset -> 204
    DELETE  /api/device/uploads/ID    the upload's bytes and its row removed -> 204
    GET     /tus-js/tus.min.js        tus-js-client's browser build (npm), for the page

An upload belongs to the visit of the device that made it: another visit's device is told
it does not exist (404). Its row (`schema.Upload`) and its chunks (`UploadStore`, sealed on
disk) survive a restart or kill -9: HEAD then answers the end of the last whole chunk. The
body is read in pieces and each piece appended as it fills, so the server holds one piece
per upload whatever the size. The first bytes must be the container the kind expects
(WebM/Matroska or MP4 for a video, JPEG for a photo), else 415 and nothing is kept. Once
whole: one object, a recording of the visit, and for a video `server.video_uploaded(id,
options)`, the processing's hook, when the server has one; options: the hand's length sent
with the video (checked as `vrmi process --hand-length-mm` is, kept with the upload), none
for the model's average. The row then stays as a receipt (its
sha256 set) so a client whose last answer was lost is told the upload is whole, not
invited to send it again.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import logging
import re
from dataclasses import dataclass

import sqlalchemy as sa
from aiohttp import web
from aiohttp.http_exceptions import HttpProcessingError

from vrmi.clinic import audit, invitations, schema, visits
from vrmi.clinic.http import address, bearer_token, fail, in_session
from vrmi.clinic.objects import new_key
from vrmi.errors import VrmiError
from vrmi.hand import check_hand_length_mm
from vrmi.streaming.log import event
from vrmi.streaming.server import find_node_package, static_files

TUS_VERSION = "1.0.0"
PREFIX = "/api/device/uploads/"
PATCH_TYPE = "application/offset+octet-stream"
# The guided capture is one or two minutes: a phone's 1080p at 12 Mbit/s is ~90 MB a
# minute, so 1 GiB refuses only what is not a capture (and bounds what one upload may fill).
MAX_VIDEO = 1 << 30
MAX_PHOTO = 32 << 20  # a full-size JPEG from a 50-megapixel camera is ~20 MB
# What the server holds of one upload at a time: each piece is one sealed chunk on disk.
PIECE = 4 << 20
# Unfinished uploads one visit may have at once: a device cannot fill the disk by opening many.
MAX_OPEN = 8
_SNIFF = 12  # bytes needed to tell a container: EBML's 4 or ISO-BMFF's size and "ftyp"
_ID = re.compile(r"U-[0-9a-f]{16}\Z")


@dataclass(frozen=True)
class Kind:
    max_size: int
    types: tuple[str, ...]  # the filetype metadata it takes (without parameters)
    what: str  # in a refusal: "a video", "a JPEG photo"

    def looks_right(self, head: bytes) -> bool:
        if self.types[0].startswith("image/"):
            return head.startswith(b"\xff\xd8\xff")
        return head.startswith(b"\x1a\x45\xdf\xa3") or head[4:8] == b"ftyp"


_VIDEO = ("video/webm", "video/mp4", "video/x-matroska", "video/quicktime")
# An upload's kind is the recording's kind it becomes (schema.RECORDING_KINDS).
KINDS = {"video": Kind(MAX_VIDEO, _VIDEO, "a video (WebM or MP4)"),
         "palm_photo": Kind(MAX_PHOTO, ("image/jpeg",), "a JPEG photo"),
         "back_photo": Kind(MAX_PHOTO, ("image/jpeg",), "a JPEG photo")}


def parse_metadata(header: str) -> dict[str, str]:
    """tus's Upload-Metadata: "key base64value,key2" -> {key: value} (a key alone: "")."""
    out = {}
    for pair in filter(None, (p.strip() for p in header.split(","))):
        key, _, value = pair.partition(" ")
        try:
            out[key] = base64.b64decode(value.strip(), validate=True).decode() if value else ""
        except (binascii.Error, UnicodeDecodeError):
            raise fail(400, f"Upload-Metadata: {key}'s value is not base64 of UTF-8 text") from None
    return out


def _number(request: web.Request, name: str) -> int:
    raw = request.headers.get(name, "")
    if not raw.isdigit() or len(raw) > 18:
        raise fail(400, f"{name}: expected a whole number of bytes, got {raw[:20]!r}")
    return int(raw)


def job_options(meta: dict[str, str], kind: str) -> dict[str, float]:
    """What a video's processing job takes from its metadata: {"hand_length_mm": mm} or {}."""
    raw = meta.get("hand_length_mm", "").strip()
    if not raw:
        return {}
    if kind != "video":
        raise fail(400, f"hand_length_mm goes with the video, not a {kind}")
    try:
        mm = float(raw)
    except ValueError:
        raise fail(400, f"hand_length_mm {raw[:20]!r}: a number of millimetres") from None
    try:
        check_hand_length_mm(mm, "hand_length_mm")
    except VrmiError as e:
        raise fail(400, str(e)) from None
    return {"hand_length_mm": mm}


def _kind(meta: dict[str, str], size: int) -> str:
    name = meta.get("kind") or "video"
    kind = KINDS.get(name)
    if kind is None:
        raise fail(400, f"kind {name!r}: one of {', '.join(KINDS)}")
    filetype = meta.get("filetype", "").split(";")[0].strip().lower()
    if filetype and filetype not in kind.types:
        raise fail(415, f"a {filetype} file is not {kind.what}; send the recording the page made")
    if size > kind.max_size:
        raise fail(413, f"{size} bytes is more than the {kind.max_size >> 20} MiB "
                        f"{name} allowed; record a shorter one")
    if size < _SNIFF:
        raise fail(415, f"{size} bytes is too short to be {kind.what}")
    return name


class TusApi:
    """The tus routes over a ClinicServer (its clinic's database, uploads and objects).
    received: the PATCH body bytes taken since start (what the bench and tests measure)."""

    def __init__(self, server) -> None:
        self.server = server
        self.received = 0
        self._locks: dict[str, asyncio.Lock] = {}
        self._stopping: set[str] = set()  # uploads being deleted: a PATCH under way stops
        self.tus_js = find_node_package("tus-js-client", "dist/tus.min.js")

    def routes(self) -> list[web.AbstractRouteDef]:
        one = PREFIX + "{id}"
        static = ([web.get(r"/tus-js/{path:tus\.min\.js}", static_files(self.tus_js / "dist"))]
                  if self.tus_js else [])
        return [*static, web.options(PREFIX, self._answer(self.options)),
                web.post(PREFIX, self._answer(self.create)),
                web.head(one, self._answer(self.head)),
                web.patch(one, self._answer(self.patch)),
                web.delete(one, self._answer(self.terminate)),
                web.options(one, self._answer(self.options))]

    def _answer(self, handler):
        """Tus-Resumable on every answer, refusals too; a request in another version: 412."""
        async def wrapped(request: web.Request) -> web.StreamResponse:
            try:
                if request.method != "OPTIONS" and request.headers.get("Tus-Resumable") != TUS_VERSION:
                    raise fail(412, f"this server speaks tus {TUS_VERSION}: send Tus-Resumable: "
                                    f"{TUS_VERSION}")
                response = await handler(request)
            except web.HTTPException as e:
                e.headers["Tus-Resumable"] = TUS_VERSION
                e.headers["Tus-Version"] = TUS_VERSION
                raise
            response.headers["Tus-Resumable"] = TUS_VERSION
            response.headers["Cache-Control"] = "no-store"
            return response
        return wrapped

    async def options(self, request: web.Request) -> web.Response:
        return web.Response(status=204, headers={
            "Tus-Version": TUS_VERSION, "Tus-Extension": "creation,termination",
            "Tus-Max-Size": str(max(k.max_size for k in KINDS.values()))})

    def _device(self, s, request: web.Request) -> schema.Device:
        return invitations.device_for(s, bearer_token(request) or "", address(self.server, request))

    def _upload(self, s, request: web.Request) -> tuple[schema.Device, schema.Upload]:
        """The device asking and its upload named in the path: another visit's is not found."""
        device = self._device(s, request)
        upload_id = request.match_info["id"]
        u = s.get(schema.Upload, upload_id) if _ID.match(upload_id) else None
        if u is None or u.visit_id != device.visit_id or u.kind not in KINDS:
            raise fail(404, "no such upload")
        return device, u

    async def create(self, request: web.Request) -> web.Response:
        if "Upload-Defer-Length" in request.headers:
            raise fail(400, "Upload-Length is required: this server does not defer it")
        size = _number(request, "Upload-Length")
        meta = parse_metadata(request.headers.get("Upload-Metadata", ""))
        kind = _kind(meta, size)
        options = job_options(meta, kind)
        where = address(self.server, request)

        def work(s):
            d = self._device(s, request)
            v = s.get_one(schema.Visit, d.visit_id)
            if v.state == "closed":
                raise fail(403, "this visit is closed; ask your clinic for a new link")
            open_now = s.scalar(sa.select(sa.func.count()).select_from(schema.Upload).where(
                schema.Upload.visit_id == v.id, schema.Upload.sha256.is_(None)))
            if open_now >= MAX_OPEN:
                raise fail(409, f"this visit has {open_now} unfinished uploads; finish or delete one")
            u = schema.Upload(id=schema.new_id("U"), visit_id=v.id, kind=kind, size=size,
                              options=options)
            s.add(u)
            s.flush()
            audit.record(s, f"device:{d.id}", "upload_started", patient_id=v.patient_id,
                         visit_id=v.id, address=where,
                         detail={"upload": u.id, "kind": kind, "bytes": size})
            return u.id

        upload_id = await in_session(self.server, work)
        return web.Response(status=201, headers={"Location": PREFIX + upload_id})

    def _lock(self, upload_id: str) -> asyncio.Lock:
        return self._locks.setdefault(upload_id, asyncio.Lock())

    async def head(self, request: web.Request) -> web.Response:
        device, u = await in_session(self.server, lambda s: self._upload(s, request))
        async with self._lock(u.id):  # a PATCH still reading finishes (or times out) first
            whole = await self._whole(u.id)
            offset = u.size if whole else await self._offset(u.id)
            if not whole and offset == u.size:
                # Every byte held but not made whole (the server stopped, or the completing
                # PATCH failed, after its last append): the client will call it done on this
                # answer and send nothing more, so it is made whole now.
                await self._complete(request, device, u)
                self._locks.pop(u.id, None)
        return web.Response(status=200, headers={"Upload-Offset": str(offset),
                                                 "Upload-Length": str(u.size)})

    async def _whole(self, upload_id: str) -> bool:
        """Whether the upload is whole (its receipt), read again under its lock: it may have
        become whole, or been deleted (404), while this request waited."""
        def work(s):
            row = s.execute(sa.select(schema.Upload.sha256).where(schema.Upload.id == upload_id)).first()
            if row is None:
                raise fail(404, "no such upload")
            return row.sha256 is not None
        return await in_session(self.server, work)

    async def _offset(self, upload_id: str) -> int:
        try:
            return await asyncio.to_thread(self.server.clinic.uploads.offset, upload_id)
        except VrmiError as e:
            event("upload_unreadable", logging.ERROR, upload=upload_id, error=str(e))
            raise fail(503, "the clinic cannot read this upload just now; try again later") from None

    async def patch(self, request: web.Request) -> web.Response:
        if request.content_type != PATCH_TYPE:
            raise fail(415, f"Content-Type: send {PATCH_TYPE}")
        offset = _number(request, "Upload-Offset")
        device, u = await in_session(self.server, lambda s: self._upload(s, request))
        length = request.content_length
        if length is not None and offset + length > u.size:
            raise fail(413, f"{offset} + {length} bytes runs past the upload's {u.size}")
        async with self._lock(u.id):
            if await self._whole(u.id):
                raise fail(409, "this upload is already whole")
            held = await self._offset(u.id)
            if offset != held:
                raise fail(409, f"Upload-Offset {offset}, but the clinic holds {held} bytes of it")
            end = await self._receive(request, u, offset)
            if end == u.size:  # under the lock: no HEAD reads chunks that assemble() removes
                await self._complete(request, device, u)
        if end == u.size:
            self._locks.pop(u.id, None)  # whole: what comes next reads only its receipt
        return web.Response(status=204, headers={"Upload-Offset": str(end)})

    async def _receive(self, request: web.Request, u: schema.Upload, offset: int) -> int:
        """Read the body in pieces, each appended once full (or at the body's end, or when the
        client goes: what arrived is kept); -> the upload's new end."""
        piece, end, timeout = bytearray(), offset, self.server.relay.limits.body_timeout_s
        try:
            while True:
                async with asyncio.timeout(timeout):
                    data = await request.content.read(PIECE - len(piece))
                if not data:
                    break
                if u.id in self._stopping:
                    raise fail(410, "this upload was deleted")
                if end + len(piece) + len(data) > u.size:
                    raise fail(413, f"more bytes than the upload's {u.size}")
                self.received += len(data)
                piece += data
                if end == 0 and len(piece) < _SNIFF:
                    continue
                if end == 0 and not KINDS[u.kind].looks_right(bytes(piece[:_SNIFF])):
                    await self._refuse_content(u)
                if len(piece) >= PIECE:
                    end = await self._append(u.id, end, piece)
                    piece = bytearray()
        except (TimeoutError, ConnectionError, HttpProcessingError):
            pass  # the client went, or stalled: keep what came, it resumes from there
        if piece and (end > 0 or len(piece) >= _SNIFF):
            end = await self._append(u.id, end, piece)
        return end

    async def _append(self, upload_id: str, end: int, piece: bytearray) -> int:
        try:
            return await asyncio.to_thread(self.server.clinic.uploads.append, upload_id, end, piece)
        except VrmiError as e:
            event("upload_not_kept", logging.ERROR, upload=upload_id, error=str(e))
            raise fail(503, "the clinic could not keep this part just now; it will be sent "
                            "again") from None

    async def _refuse_content(self, u: schema.Upload) -> None:
        await self._forget(u.id)
        kind = KINDS[u.kind]
        raise fail(415, f"this file is not {kind.what}: its first bytes are no "
                        f"{'JPEG' if kind.types[0].startswith('image/') else 'WebM, Matroska or MP4'}")

    async def _forget(self, upload_id: str) -> None:
        await asyncio.to_thread(self.server.clinic.uploads.discard, upload_id)

        def work(s):
            s.execute(sa.delete(schema.Upload).where(schema.Upload.id == upload_id))
        await in_session(self.server, work)
        self._locks.pop(upload_id, None)

    async def _complete(self, request: web.Request, device: schema.Device, u: schema.Upload) -> None:
        """The whole upload: one object, a recording of the visit, the row kept as a receipt;
        bytes the visit already has of that kind: nothing more kept (the row goes)."""
        key, where = new_key(), address(self.server, request)
        info = await asyncio.to_thread(self.server.clinic.uploads.assemble, u.id, key)

        def work(s):
            repeated = s.scalar(sa.select(schema.Upload.id).where(
                schema.Upload.visit_id == u.visit_id, schema.Upload.kind == u.kind,
                schema.Upload.sha256 == info.sha256))
            if repeated is not None:  # the same bytes the visit already has (a photo of a still
                s.execute(sa.delete(schema.Upload).where(schema.Upload.id == u.id))  # frame)
                return None
            v = s.get_one(schema.Visit, u.visit_id)
            r = visits.add_recording(s, v, u.kind, "upload", key, info.sha256, info.size,
                                     actor=f"device:{device.id}", address=where)
            s.execute(sa.update(schema.Upload).where(schema.Upload.id == u.id)
                      .values(sha256=info.sha256))
            return r.id

        try:
            recording_id = await in_session(self.server, work)
        except BaseException:
            await asyncio.to_thread(self.server.clinic.objects.delete, key)
            raise
        if recording_id is None:  # whole, and already the visit's: one copy, no second job
            await asyncio.to_thread(self.server.clinic.objects.delete, key)
            event("upload_repeated", upload=u.id, kind=u.kind, bytes=info.size)
            return
        event("upload_whole", upload=u.id, kind=u.kind, bytes=info.size, recording=recording_id)
        if u.kind == "video":
            try:
                await self.server.video_uploaded(recording_id, dict(u.options or {}))
            except Exception as e:  # the recording is kept: a job not started is not a lost upload
                event("processing_not_started", logging.ERROR, recording=recording_id,
                      error=type(e).__name__)

    async def terminate(self, request: web.Request) -> web.Response:
        where = address(self.server, request)
        _, u = await in_session(self.server, lambda s: self._upload(s, request))

        def work(s):
            d, u = self._upload(s, request)  # again, under the lock: it may be whole by now
            if u.sha256:
                raise fail(409, "the clinic has already received this; ask your clinic to delete it")
            audit.record(s, f"device:{d.id}", "upload_deleted", visit_id=u.visit_id, address=where,
                         patient_id=s.scalar(sa.select(schema.Visit.patient_id)
                                             .where(schema.Visit.id == u.visit_id)),
                         detail={"upload": u.id, "kind": u.kind})

        self._stopping.add(u.id)  # "stop and delete" now, not once a PATCH under way ends
        try:
            async with self._lock(u.id):
                await in_session(self.server, work)
                await self._forget(u.id)
        finally:
            self._stopping.discard(u.id)
        return web.Response(status=204)
