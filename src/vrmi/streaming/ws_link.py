"""The patient's WebSocket link to the relay (/ws/patient over TLS).

Everything goes on one reliable, ordered socket, poses too: the Publisher keeps only the
newest unsent pose, so a slow link loses stale poses instead of queueing them.
"""

from __future__ import annotations

import aiohttp

from vrmi.streaming import wire
from vrmi.streaming.errors import Refused
from vrmi.streaming.invitation import Invitation, Tls


class WSLink:
    """A WebSocket over TLS: everything reliable and in order, poses too."""

    def __init__(self, http: aiohttp.ClientSession, ws: aiohttp.ClientWebSocketResponse) -> None:
        self._http, self._ws = http, ws

    @classmethod
    async def open(cls, inv: Invitation, tls: Tls) -> WSLink:
        http = aiohttp.ClientSession()
        try:
            ws = await http.ws_connect(f"{inv.base_url}/ws/patient", protocols=("vrmi.1",),
                                       headers={"Authorization": f"Bearer {inv.token}"},
                                       ssl=tls, heartbeat=15, max_msg_size=wire.MAX_MESSAGE + 1)
        except aiohttp.WSServerHandshakeError as e:
            await http.close()
            if e.status in (401, 403):
                raise Refused(f"server refused the invitation ({e.status})") from None
            raise
        except BaseException:
            await http.close()
            raise
        return cls(http, ws)

    async def send(self, data: bytes) -> None:
        await self._ws.send_bytes(data)

    send_pose = send

    async def recv(self) -> bytes | None:
        msg = await self._ws.receive()
        if msg.type == aiohttp.WSMsgType.BINARY:
            return msg.data
        if msg.type == aiohttp.WSMsgType.CLOSE and msg.data in (4403, 4409):
            raise Refused(f"server closed the uplink: {msg.extra or msg.data}")
        return None

    async def close(self) -> None:
        await self._ws.close()
        await self._http.close()
