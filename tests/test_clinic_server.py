"""The clinic's server end to end, over real HTTPS and WSS, on SQLite and PostgreSQL: a
clinician signs in, makes a patient and a visit, the patient's device redeems the invitation
(a second device is refused and the clinician told), uploads, and the doctor sees and
downloads it; a restart keeps all of it, and the device's token still opens the room."""

from __future__ import annotations

import asyncio
import hashlib
import os
from pathlib import Path

import aiohttp
import pytest
import sqlalchemy as sa

from test_streaming_server import STREAM, until
from vrmi.clinic import accounts, audit, schema
from vrmi.clinic.server import ClinicConfig, ClinicServer
from vrmi.errors import VrmiError
from vrmi.streaming.invitation import parse_invitation, redeem, tls_for
from vrmi.streaming.publisher import Publisher

PASSWORD = "correct horse battery staple"


def config(tmp_path: Path, database_url: str) -> ClinicConfig:
    return ClinicConfig(data=tmp_path / "data", database=database_url, port=0, quic=False,
                        master_key_file=None)


def add_clinician(server: ClinicServer, username: str, role: str = "clinician") -> None:
    with server.clinic.db.session() as s:
        accounts.add_clinician(s, username, f"Dr {username.title()}", PASSWORD, role=role)


class Browser:
    """A clinician's browser: the session cookie in its jar, the CSRF value it was answered."""

    def __init__(self, server: ClinicServer, http: aiohttp.ClientSession) -> None:
        self.server, self.http, self.csrf = server, http, ""
        self.pin = aiohttp.Fingerprint(bytes.fromhex(server.relay.fingerprint))

    async def call(self, method: str, path: str, body: dict | None = None) -> tuple[int, dict | bytes]:
        async with self.http.request(method, self.server.base_url + path, json=body, ssl=self.pin,
                                     headers={"X-Vrmi-CSRF": self.csrf}) as r:
            data = await r.json() if r.content_type == "application/json" else await r.read()
            return r.status, data

    async def sign_in(self, username: str, password: str = PASSWORD) -> int:
        status, body = await self.call("POST", "/api/signin", {"username": username, "password": password})
        if status == 200:
            self.csrf = body["csrf"]
        return status


def browser_session() -> aiohttp.ClientSession:
    # unsafe: the jar takes cookies from an IP address (the server is 127.0.0.1).
    return aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True))


def run(tmp_path, database_url, body, restart=None):
    async def main():
        os.environ["XDG_DATA_HOME"] = str(tmp_path / "patient-home")
        server = ClinicServer(config(tmp_path, database_url))
        await server.start()
        try:
            async with browser_session() as http:
                state = await asyncio.wait_for(body(server, Browser(server, http)), 60)
        finally:
            await server.stop()
        if restart is not None:
            again = ClinicServer(config(tmp_path, database_url))
            await again.start()
            try:
                async with browser_session() as http:
                    await asyncio.wait_for(restart(again, Browser(again, http), state), 60)
            finally:
                await again.stop()

    asyncio.run(main())


async def new_visit(b: Browser) -> dict:
    status, p = await b.call("POST", "/api/patients", {"reference": "MRN-1", "name": "Ada Lovelace"})
    assert status == 201, p
    status, v = await b.call("POST", f"/api/patients/{p['patient']['id']}/visits", {})
    assert status == 201, v
    return v


def test_signin_visit_device_binding_upload_and_restart(tmp_path, database_url):
    blob = os.urandom(300_000)

    async def first(server, b):
        add_clinician(server, "ada")
        assert await b.sign_in("ada", "wrong password!!") == 401
        assert await b.sign_in("ada") == 200
        cookie = next(c for c in b.http.cookie_jar if c.key == accounts.COOKIE_NAME)
        assert cookie["httponly"] and cookie["secure"] and cookie["samesite"] == "Strict"
        v = await new_visit(b)
        inv = parse_invitation(v["invite"])
        assert inv.invite and inv.fingerprint == server.relay.fingerprint
        tls = tls_for(inv)
        joined = await redeem(inv, tls, devices=tmp_path / "phone")
        with pytest.raises(VrmiError, match="another device"):
            await redeem(inv, tls, devices=tmp_path / "laptop")
        status, visit = await b.call("GET", f"/api/visits/{v['visit']['id']}")
        assert status == 200 and "second device" in visit["notices"][0]["message"]
        pub = Publisher(joined, tls)
        pub.set_stream(STREAM)
        task = asyncio.create_task(pub.run())
        await asyncio.wait_for(pub.publish_blob("recording", blob), 30)
        pub.stop()
        await task
        status, visit = await b.call("GET", f"/api/visits/{v['visit']['id']}")
        (rec,) = visit["recordings"]
        assert rec["sha256"] == hashlib.sha256(blob).hexdigest() and rec["size"] == len(blob)
        status, data = await b.call("GET", f"/api/recordings/{rec['id']}")
        assert status == 200 and data == blob
        return {"visit": v["visit"]["id"], "recording": rec["id"], "token": joined.token}

    async def second(server, b, state):
        assert await b.sign_in("ada") == 200
        status, data = await b.call("GET", f"/api/recordings/{state['recording']}")
        assert status == 200 and data == blob
        status, watch = await b.call("POST", f"/api/visits/{state['visit']}/watch")
        assert status == 200
        pin = aiohttp.Fingerprint(bytes.fromhex(server.relay.fingerprint))
        ws = await b.http.ws_connect(f"wss://127.0.0.1:{server.relay.port}/ws/doctor", ssl=pin,
                                     protocols=("vrmi.1", f"bearer.{watch['token']}"))
        msg = await until(ws, lambda kind, m: kind == "state")
        assert "recording" in msg["blobs"]  # restored into the reopened room
        await ws.close()
        # The device's room token outlived the restart.
        ws = await b.http.ws_connect(f"wss://127.0.0.1:{server.relay.port}/ws/patient", ssl=pin,
                                     headers={"Authorization": f"Bearer {state['token']}"})
        await ws.close()
        with server.clinic.db.session() as s:
            assert audit.verify(s).broken_at is None
            actions = set(s.scalars(sa.select(schema.AuditEvent.action)))
        assert {"signin", "add_recording", "watch", "server_started", "download_recording"} <= actions

    run(tmp_path, database_url, first, second)


def test_no_cookie_no_csrf_nothing_served(tmp_path, database_url):
    async def body(server, b):
        add_clinician(server, "bob")
        assert (await b.call("GET", "/api/patients"))[0] == 401
        assert await b.sign_in("bob") == 200
        csrf, b.csrf = b.csrf, ""
        assert (await b.call("POST", "/api/patients", {}))[0] == 403  # no CSRF header
        b.csrf = csrf
        v = await new_visit(b)
        assert (await b.call("POST", "/api/signout"))[0] == 200
        assert (await b.call("GET", f"/api/visits/{v['visit']['id']}"))[0] == 401

    run(tmp_path, database_url, body)


def test_wrong_invitation_codes_are_throttled_per_address(tmp_path, database_url):
    from vrmi.streaming.limits import CODE_FAILURES_PER_MINUTE

    async def body(server, b):
        for i in range(CODE_FAILURES_PER_MINUTE):
            status, said = await b.call("POST", "/api/join", {"code": f"ZZZZ-{i:04d}"})
            assert status == 401 and "invitation" in said["error"]
        status, said = await b.call("POST", "/api/join", {"code": "ZZZZ-9999"})
        assert status == 429 and "wait a minute" in said["error"]

    run(tmp_path, database_url, body)
