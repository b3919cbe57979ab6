"""The relay: HTTPS for the doctor's page and the room API, WSS for both legs.

Routes (every one over TLS; tokens travel in the Authorization header, or for
a browser's WebSocket in the subprotocol list as "bearer.<token>", never in a
URL, so no access log can hold one):

    GET    /                     the doctor's page (vrmi/web), three.js at /three/, and the
                                 IWER WebXR emulator at /iwer/ when installed (find_node_package)
                                 and three-mesh-ui (the VR panel) at /three-mesh-ui/
    GET    /api/health           liveness and counters, nothing about rooms' content
    POST   /api/rooms            new room (Bearer: the server's doctor key)
    POST   /api/redeem           {"code"} -> a patient token (single use)
    GET    /api/room             room state and counters (doctor)
    POST   /api/room/invite      revoke the patient's tokens, issue new ones (doctor)
    DELETE /api/room             close the room, revoke every token (doctor)
    GET    /api/room/blob/NAME   the latest model / texture / recording / meshes / keyframes (doctor)
    GET    /ws/patient           the uplink (patient token)
    GET    /ws/doctor            the downlink (doctor token)
"""

from __future__ import annotations

import asyncio
import base64
import hashlib
import json
import logging
import os
import re
import secrets
from collections.abc import Iterable
from pathlib import Path
from typing import Any, NoReturn

from aiohttp import WSMessage, WSMsgType, web
from aiohttp.typedefs import Handler

from vrmi.errors import VrmiError
from vrmi.streaming import wire
from vrmi.streaming.errors import AuthError, WireError
from vrmi.streaming.guard import Gate, HttpGate, Rate, TrustedProxies
from vrmi.streaming.limits import (
    CLOSE_DRAIN_S,
    CLOSE_TOO_SLOW,
    MAX_REQUEST_BODY,
    PRUNE_INTERVAL_S,
    WS_HEARTBEAT_S,
    Limits,
)
from vrmi.streaming.log import event
from vrmi.streaming.outbox import Viewer
from vrmi.streaming.registry import Registry
from vrmi.streaming.rooms import DOCTOR, PATIENT, Room
from vrmi.streaming.tls import fingerprint, server_context

WEB_DIR = Path(__file__).resolve().parent.parent / "web"
IWER_MODULE = "build/iwer.module.js"
# The in-headset panel's UI library and the MSDF font it ships (web/xr_panel.js).
PANEL_UI = r"{path:build/three-mesh-ui\.module\.js|examples/assets/Roboto-msdf\.(?:json|png)}"


def find_node_package(name: str, marker: str) -> Path | None:
    """node_modules/NAME, installed by `npm ci` (no CDN): $VRMI_<NAME>_DIR, the working
    folder, or the source checkout this package runs from; None when not installed."""
    env = os.environ.get(f"VRMI_{re.sub('[^A-Z]+', '_', name.upper()).strip('_')}_DIR")
    candidates = [Path(env)] if env else []
    candidates += [WEB_DIR / "vendor" / name]  # before node_modules: a built wheel's copy (setup.py)
    candidates += [Path.cwd() / "node_modules" / name]
    candidates += [p / "node_modules" / name for p in Path(__file__).resolve().parents]
    return next((c for c in candidates if (c / marker).is_file()), None)


def find_page_package(name: str, marker: str) -> Path:
    """A package the doctor's page cannot do without (three.js, three-mesh-ui)."""
    found = find_node_package(name, marker)
    if found is None:
        env = f"VRMI_{re.sub('[^A-Z]+', '_', name.upper()).strip('_')}_DIR"
        raise VrmiError(f"{name} not found: install a built vrmi wheel, or run `npm ci` in the vrmi "
                        f"checkout, or set {env}")
    return found


def bearer(request: web.Request) -> str | None:
    auth = request.headers.get("Authorization", "")
    if auth.startswith("Bearer "):
        return auth[7:].strip()
    for proto in request.headers.get("Sec-WebSocket-Protocol", "").split(","):
        proto = proto.strip()
        if proto.startswith("bearer."):
            return proto[7:]
    return None


def static_files(root: Path):
    """A handler serving the files under root at {path} (nothing outside it)."""
    root = root.resolve()
    types = {".js": "text/javascript", ".css": "text/css", ".html": "text/html",
             ".json": "application/json", ".png": "image/png", ".wasm": "application/wasm",
             ".svg": "image/svg+xml"}

    async def handler(request: web.Request) -> web.StreamResponse:
        target = (root / request.match_info["path"]).resolve()
        if root not in target.parents or not target.is_file():
            raise web.HTTPNotFound()
        # Plain bytes, not FileResponse: its sendfile fallback over TLS raises when a
        # client hangs up mid-file.
        return web.Response(body=target.read_bytes(),
                            content_type=types.get(target.suffix, "application/octet-stream"))

    return handler


_IMPORTMAP = re.compile(rb'<script type="importmap">(.*?)</script>', re.S)


class RelayServer:
    """One aiohttp application on one TLS port; QUIC (quic_relay.py) may share the port number.

    limits: what each connection may do and how many there may be (limits.Limits);
    trusted_proxies: reverse proxies (addresses or networks) whose forwarded client
    address is believed, for the wrong-code throttle; nobody's by default.
    room_api: the relay's own room API (a doctor key makes rooms, links carry tokens):
    the relay alone has it; the clinic's server has its own (vrmi.clinic.api) in routes,
    which are served besides the pages, the WebSockets and /api/health."""

    def __init__(self, cert: Path, key: Path, host: str = "127.0.0.1", port: int = 8443,
                 registry: Registry | None = None, doctor_key: str | None = None,
                 public_host: str | None = None, prune_interval_s: float = PRUNE_INTERVAL_S,
                 limits: Limits | None = None, trusted_proxies: Iterable[str] = (),
                 room_api: bool = True, routes: Iterable[web.AbstractRouteDef] = ()) -> None:
        self.cert, self.key, self.host, self.port = Path(cert), Path(key), host, port
        self.public_host = public_host or host
        self.registry = registry or Registry()
        self.doctor_key = doctor_key or secrets.token_urlsafe(32)
        self.fingerprint = fingerprint(self.cert)
        self.three = find_page_package("three", "build/three.module.js")
        # IWER (a WebXR emulator) lets a desktop browser try the VR view: optional.
        self.iwer = find_node_package("iwer", IWER_MODULE)
        self.panel_ui = find_page_package("three-mesh-ui", "build/three-mesh-ui.module.js")
        self.counters: dict[str, int] = {"rejected": 0, "connections": 0}
        self.prune_interval_s = prune_interval_s
        self.limits = limits or Limits()
        self.trusted = TrustedProxies(trusted_proxies)
        self.gate = Gate(self.limits.max_connections, self.limits.max_connections_per_address,
                         self.trusted)
        self._runner: web.AppRunner | None = None
        self._listener: asyncio.Server | None = None
        self._http: HttpGate | None = None
        self._tasks: set[asyncio.Task] = set()
        self._index, self._csp = self._page()
        self.room_api, self.routes = room_api, list(routes)

    # --- lifecycle ---------------------------------------------------------------------

    async def start(self) -> int:
        """Listen; returns the port (useful with port=0)."""
        app = web.Application(client_max_size=MAX_REQUEST_BODY, middlewares=[self._headers])
        app.add_routes([
            web.get("/", self._page_handler),
            *([web.get("/join", self._page_handler)] if self.room_api else []),
            web.get("/favicon.ico", _no_content),
            web.get("/web/{path:.+}", static_files(WEB_DIR)),
            web.get("/three/{path:(build|examples/jsm)/.+}", static_files(self.three)),
            *([web.get(r"/iwer/{path:build/iwer\.module\.js}", static_files(self.iwer))]
              if self.iwer else []),
            web.get(f"/three-mesh-ui/{PANEL_UI}", static_files(self.panel_ui)),
            web.get("/api/health", self._health),
            *(self._room_routes() if self.room_api else []),
            web.get("/api/room", self._room_info),
            *self.routes,
            web.get("/ws/patient", self._ws_patient),
            web.get("/ws/doctor", self._ws_doctor),
        ])
        # aiohttp closes a connection idle this long without a whole request head: the header
        # deadline (slowloris), from the connection's start or its last response.
        self._runner = web.AppRunner(app, access_log=None, handle_signals=False,
                                     keepalive_timeout=self.limits.header_timeout_s)
        await self._runner.setup()
        assert self._runner.server is not None
        # Our own listener, not a TCPSite: every connection passes the gate (caps, request rate).
        self._http = HttpGate(self._runner.server, self.gate, self.limits)
        self._listener = await asyncio.get_running_loop().create_server(
            self._http, self.host, self.port, ssl=server_context(self.cert, self.key),
            ssl_handshake_timeout=self.limits.handshake_timeout_s)
        self.port = int(self._listener.sockets[0].getsockname()[1])
        self._tasks.add(asyncio.create_task(self._prune_loop()))
        event("server_started", host=self.host, port=self.port, cert_sha256=self.fingerprint)
        return self.port

    def _room_routes(self) -> list[web.AbstractRouteDef]:
        return [web.post("/api/rooms", self._create_room), web.post("/api/redeem", self._redeem),
                web.post("/api/room/invite", self._reinvite), web.get("/api/room/blob/{name}", self._blob),
                web.delete("/api/room", self._close_room)]

    async def stop(self) -> None:
        for t in self._tasks:
            t.cancel()
        if self._listener:
            self._listener.close()
        if self._runner:
            await self._runner.cleanup()
        event("server_stopped")

    async def _prune_loop(self) -> None:
        while True:
            await asyncio.sleep(self.prune_interval_s)
            try:
                await self.sweep()
            except Exception as e:  # one bad sweep must not end the loop
                event("sweep_failed", logging.ERROR, error=type(e).__name__)

    async def sweep(self) -> None:
        """Forget expired tokens, codes and rooms; end the connections they no longer open."""
        for room in self.registry.prune():
            event("room_expired", room=room.id)
            room.broadcast(wire.encode_control({"kind": "closed"}))
            await self.end_connections(room, b"room expired")
        for room in list(self.registry.rooms.values()):
            for conn, (token, scope) in list(room.connections.items()):
                try:
                    self.registry.authorize(token, scope)
                except AuthError as e:
                    room.connections.pop(conn, None)
                    event("connection_ended", room=room.id, scope=scope, reason=e.reason)
                    await conn.close(code=4000 + e.status, message=e.reason.encode())

    async def end_connections(self, room: Room, reason: bytes) -> None:
        """Close every connection of a room (doctors get what is queued first, a while)."""
        for _ in range(round(CLOSE_DRAIN_S / 0.01)):
            if not any(v.pending for v in room.viewers):
                break
            await asyncio.sleep(0.01)
        conns = list(room.connections)
        if room.patient is not None and room.patient not in room.connections:
            conns.append(room.patient)
        room.connections.clear()
        for conn in conns:
            await conn.close(code=4403, message=reason)

    @property
    def base_url(self) -> str:
        return f"https://{self.public_host}:{self.port}"

    def invite_link(self, patient_token: str) -> str:
        return f"{self.base_url}/join#token={patient_token}&fp={self.fingerprint}"

    def doctor_link(self, doctor_token: str) -> str:
        return f"{self.base_url}/#doctor={doctor_token}"

    # --- pages ---------------------------------------------------------------------------

    def _page(self) -> tuple[bytes, str]:
        html = (WEB_DIR / "index.html").read_bytes()
        # Import maps must be inline: allow exactly this one by its hash.
        m = _IMPORTMAP.search(html)
        digest = base64.b64encode(hashlib.sha256(m.group(1)).digest()).decode() if m else ""
        # Draco's decoder (three's DRACOLoader) runs WebAssembly in a worker made from a blob: URL.
        csp = (f"default-src 'self'; script-src 'self' 'sha256-{digest}' 'wasm-unsafe-eval'; "
               "worker-src blob:; "
               "img-src 'self' blob: data:; connect-src 'self' blob: data:; style-src 'self'; "
               "object-src 'none'; base-uri 'none'; frame-ancestors 'none'")
        return html, csp

    @web.middleware
    async def _headers(self, request: web.Request, handler: Handler) -> web.StreamResponse:
        try:
            rate = self._http.rate(request.transport) if self._http else None
            if rate is not None and not rate.allow():
                raise web.HTTPTooManyRequests(text='{"error": "too many requests on this connection"}',
                                              content_type="application/json",
                                              headers={"Connection": "close"})
            response = await handler(request)
        except web.HTTPException as e:
            self._secure(request, e)
            raise
        if not isinstance(response, web.WebSocketResponse):
            self._secure(request, response)
        return response

    @staticmethod
    def _secure(request: web.Request, response: web.StreamResponse) -> None:
        response.headers.setdefault("X-Content-Type-Options", "nosniff")
        response.headers.setdefault("Referrer-Policy", "no-referrer")
        response.headers["Strict-Transport-Security"] = "max-age=31536000"  # every route is HTTPS
        if request.path.startswith("/api/"):
            response.headers["Cache-Control"] = "no-store"

    async def _page_handler(self, request: web.Request) -> web.Response:
        return web.Response(body=self._index, content_type="text/html",
                            headers={"Content-Security-Policy": self._csp})

    # --- the room API --------------------------------------------------------------------

    def _authorize(self, request: web.Request, scope: str) -> Room:
        try:
            return self.registry.authorize(bearer(request), scope)
        except AuthError as e:
            self._denied(request, e)

    def _denied(self, request: web.Request, e: AuthError) -> NoReturn:
        event("auth_denied", logging.WARNING, route=request.path, status=e.status, reason=e.reason)
        raise _http_error(e)

    async def _health(self, request: web.Request) -> web.Response:
        return web.json_response({"ok": True, "rooms": len(self.registry.rooms), **self.counters,
                                  "connections_open": self.gate.held,
                                  "connections_refused": self.gate.refused})

    async def _create_room(self, request: web.Request) -> web.Response:
        if not secrets.compare_digest((bearer(request) or "").encode(), self.doctor_key.encode()):
            self._denied(request, AuthError(401, "no valid doctor key"))
        room, doctor, patient, code = self.registry.create_room()
        event("room_created", room=room.id)
        return web.json_response({
            "room": room.id, "doctor_token": doctor, "patient_token": patient, "code": code,
            "invite": self.invite_link(patient), "doctor_link": self.doctor_link(doctor),
            "cert_sha256": self.fingerprint, "expires_in_s": self.registry.token_ttl_s,
            "code_expires_in_s": self.registry.code_ttl_s,
        }, status=201)

    async def _redeem(self, request: web.Request) -> web.Response:
        try:
            async with asyncio.timeout(self.limits.body_timeout_s):
                data = await request.read()
        except TimeoutError:
            raise web.HTTPRequestTimeout(text='{"error": "the request body came too slowly"}',
                                         content_type="application/json",
                                         headers={"Connection": "close"}) from None
        try:
            body = wire.parse_json(data, "redeem")
        except WireError:
            body = None
        code = body.get("code") if isinstance(body, dict) else None
        if not isinstance(code, str):
            raise web.HTTPBadRequest(text='{"error": "send {\\"code\\": \\"ABCD-EFGH\\"}"}',
                                     content_type="application/json")
        try:
            client = self.trusted.client(request.remote, request.headers)
            token = self.registry.redeem(code, client=client)
        except AuthError as e:
            self._denied(request, e)
        room = self.registry.authorize(token, PATIENT)
        event("code_redeemed", room=room.id)
        return web.json_response({"token": token, "room": room.id})

    def _room_json(self, room: Room) -> dict[str, Any]:
        return {
            "room": room.id, "patient": "live" if room.patient is not None else "offline",
            "stream": room.stream, "viewers": len(room.viewers), "stats": dict(room.stats),
            "blobs": {k: {"sha256": b.digest, "size": len(b.data)} for k, b in room.blobs.items()},
        }

    async def _room_info(self, request: web.Request) -> web.Response:
        return web.json_response(self._room_json(self._authorize(request, DOCTOR)))

    async def _reinvite(self, request: web.Request) -> web.Response:
        room = self._authorize(request, DOCTOR)
        token, code = self.registry.reinvite(room)
        if room.patient is not None:
            await room.patient.close(code=4403, message=b"invitation revoked")
        event("patient_reinvited", room=room.id)
        return web.json_response({"patient_token": token, "code": code,
                                  "invite": self.invite_link(token)})

    async def _close_room(self, request: web.Request) -> web.Response:
        room = self._authorize(request, DOCTOR)
        self.registry.close_room(room)
        room.broadcast(wire.encode_control({"kind": "closed"}))
        await self.end_connections(room, b"room closed")
        event("room_closed", room=room.id)
        return web.json_response({"closed": room.id})

    async def _blob(self, request: web.Request) -> web.Response:
        room = self._authorize(request, DOCTOR)
        blob = room.blobs.get(request.match_info["name"])
        if blob is None:
            raise web.HTTPNotFound()
        return web.Response(body=blob.data, content_type="application/octet-stream",
                            headers={"ETag": f'"{blob.digest}"'})

    # --- WebSockets ------------------------------------------------------------------------

    async def _open_ws(self, request: web.Request) -> web.WebSocketResponse:
        # Oversized messages close the socket with 1009 before they are read whole (aiohttp's
        # limit is exclusive, hence the + 1).
        ws = web.WebSocketResponse(protocols=("vrmi.1",), max_msg_size=wire.MAX_MESSAGE + 1,
                                   heartbeat=WS_HEARTBEAT_S, compress=False)
        await ws.prepare(request)
        self.counters["connections"] += 1
        return ws

    def _count_bad(self, room: Room, msg: WSMessage) -> None:
        """A text frame or a broken one: counted; aiohttp closes the socket on the latter."""
        self.counters["rejected"] += 1
        room.reject(WireError("message: " + ("text frame" if msg.type == WSMsgType.TEXT
                                                  else "oversized or broken")))

    async def _still_allowed(self, request: web.Request, ws: web.WebSocketResponse,
                             scope: str) -> Room | None:
        """Authorize again once the handshake is done: a reinvite or a closed room during
        it must not let a revoked token in. -> the room, or None (the socket is closed)."""
        token = bearer(request)
        try:
            room = self.registry.authorize(token, scope)
        except AuthError as e:
            event("auth_denied", logging.WARNING, route=request.path, status=e.status,
                  reason=e.reason)
            await ws.close(code=4000 + e.status, message=e.reason.encode())
            return None
        room.connections[ws] = (token, scope)
        return room

    async def _ws_patient(self, request: web.Request) -> web.WebSocketResponse:
        self._authorize(request, PATIENT)
        ws = await self._open_ws(request)
        room = await self._still_allowed(request, ws, PATIENT)
        if room is None:
            return ws
        old = room.attach_patient(ws)
        if old is not None:
            await old.close(code=4409, message=b"replaced by a newer connection")
        event("patient_connected", room=room.id, transport="wss")
        before = room.stats["rejected"]
        rate = Rate(self.limits.patient_messages_per_s, self.limits.patient_burst)
        try:
            async for msg in ws:
                await rate.wait()
                if msg.type != WSMsgType.BINARY:
                    self._count_bad(room, msg)
                    continue
                for reply in room.on_patient_message(msg.data):
                    await ws.send_bytes(reply)
        except ConnectionResetError:  # the patient left while a reply was going out
            pass
        finally:
            room.connections.pop(ws, None)
            room.detach_patient(ws)
            self.counters["rejected"] += room.stats["rejected"] - before
            event("patient_disconnected", room=room.id, transport="wss",
                  rejected=room.stats["rejected"] - before, close_code=ws.close_code)
        return ws

    async def _ws_doctor(self, request: web.Request) -> web.WebSocketResponse:
        self._authorize(request, DOCTOR)
        ws = await self._open_ws(request)
        room = await self._still_allowed(request, ws, DOCTOR)
        if room is None:
            return ws
        viewer = room.join()
        event("doctor_connected", room=room.id, viewers=len(room.viewers))

        async def send() -> None:
            while not ws.closed:
                await ws.send_bytes(await viewer.next())  # awaits the socket's drain

        sender = asyncio.create_task(send())
        closer = asyncio.create_task(self._close_when_behind(ws, room, viewer, sender))
        rate = Rate(self.limits.doctor_messages_per_s, self.limits.doctor_burst)
        try:
            async for msg in ws:
                await rate.wait()
                if msg.type != WSMsgType.BINARY:
                    self._count_bad(room, msg)
                    continue
                for reply in room.on_doctor_message(msg.data):
                    viewer.push_control(reply)
        finally:
            sender.cancel()
            if viewer.behind.is_set():  # its close ended the loop: let the close frame out
                await closer
            closer.cancel()
            room.connections.pop(ws, None)
            room.leave(viewer)
            event("doctor_disconnected", room=room.id, poses_replaced=viewer.replaced)
        return ws


    @staticmethod
    async def _close_when_behind(ws: web.WebSocketResponse, room: Room, viewer: Viewer,
                                 sender: asyncio.Task) -> None:
        """A doctor that lets its control messages pile up is closed, not skipped past: it
        reconnects and gets the whole state (what it has received so far is unbroken)."""
        await viewer.behind.wait()
        sender.cancel()  # it waits for the socket; a frame it wrote is out whole already
        event("doctor_too_slow", logging.WARNING, room=room.id)
        await ws.close(code=CLOSE_TOO_SLOW, message=b"too slow for the control messages; reconnect")


def _http_error(e: AuthError) -> web.HTTPException:
    cls = {401: web.HTTPUnauthorized, 403: web.HTTPForbidden, 429: web.HTTPTooManyRequests}[e.status]
    return cls(text=json.dumps({"error": e.reason}), content_type="application/json")


async def _no_content(request: web.Request) -> web.Response:
    return web.Response(status=204)
