"""What every clinic route shares: JSON in and out, one clear error, who is asking.

The database is reached through `in_session`, which runs the work in a thread (sign-in's
argon2 and a full disk's slow fsync must not stall the relay's live frames) inside one
transaction: committed when it returns, rolled back when it raises (a refusal's audit event
is then recorded on its own).
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from typing import Any, TypeVar

from aiohttp import web
from sqlalchemy.orm import Session

from vrmi.clinic import access
from vrmi.errors import VrmiError
from vrmi.streaming import wire
from vrmi.streaming.errors import WireError

T = TypeVar("T")


class _TooLarge(web.HTTPClientError):
    """413 with our own sentence: aiohttp's HTTPRequestEntityTooLarge wants its own sizes."""

    status_code = 413


_STATUS = {400: web.HTTPBadRequest, 401: web.HTTPUnauthorized, 403: web.HTTPForbidden,
           404: web.HTTPNotFound, 409: web.HTTPConflict, 410: web.HTTPGone,
           412: web.HTTPPreconditionFailed, 413: _TooLarge,
           415: web.HTTPUnsupportedMediaType, 429: web.HTTPTooManyRequests,
           500: web.HTTPInternalServerError, 503: web.HTTPServiceUnavailable}


def fail(status: int, message: str, retry_after_s: int | None = None) -> web.HTTPException:
    """The one answer to a request refused: its status and a sentence, as JSON."""
    headers = {"Retry-After": str(retry_after_s)} if retry_after_s else None
    return _STATUS.get(status, web.HTTPBadRequest)(text=json.dumps({"error": message}),
                                                  content_type="application/json", headers=headers)


def refusal(e: VrmiError) -> web.HTTPException:
    """A VrmiError from the records (with its `status`, 400 without one) as an HTTP answer."""
    return fail(getattr(e, "status", 400), str(e), getattr(e, "retry_after_s", None))


async def in_session(server, work: Callable[[Session], T]) -> T:
    def run() -> T:
        # access.session: a refusal's audit event is kept although its transaction rolls back.
        with access.session(server.clinic.db) as s:
            return work(s)

    try:
        return await asyncio.to_thread(run)
    except VrmiError as e:
        raise refusal(e) from None


async def json_body(request: web.Request, limits) -> dict[str, Any]:
    try:
        async with asyncio.timeout(limits.body_timeout_s):
            data = await request.read()
    except TimeoutError:
        raise fail(400, "the request body came too slowly") from None
    try:
        body = wire.parse_json(data, "request") if data else {}
    except WireError as e:
        raise fail(400, str(e)) from None
    if not isinstance(body, dict):
        raise fail(400, "send a JSON object")
    return body


def field(body: dict[str, Any], name: str, kind: type | tuple[type, ...] = str,
          required: bool = True, max_len: int = 256) -> Any:
    value = body.get(name)
    if value is None and not required:
        return None
    if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
        raise fail(400, f"{name}: expected {'text' if kind is str else 'a number'}")
    if isinstance(value, str) and len(value) > max_len:
        raise fail(400, f"{name}: at most {max_len} characters")
    return value


def address(server, request: web.Request) -> str | None:
    """The client's address (the one a trusted proxy forwards), for throttles and the audit."""
    return server.relay.trusted.client(request.remote, request.headers)


def bearer_token(request: web.Request) -> str | None:
    auth = request.headers.get("Authorization", "")
    return auth[7:].strip() if auth.startswith("Bearer ") else None
