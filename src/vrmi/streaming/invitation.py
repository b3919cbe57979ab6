"""The patient's invitation: the link or short code it is given, how its server is trusted,
and trading it for a token.

Links carry their secret and the certificate's fingerprint in the fragment, which never
reaches a server log. A clinic's link (https://HOST:PORT/join#invite=SECRET&fp=SHA256) and
its short code are redeemed once, by one device, at /api/join for a device credential,
kept in the user's data folder so that the same device comes back; the credential is traded
for a room token at /api/device/connect. The relay alone's link (#token=T) carries the room
token itself, and its short code is redeemed at /api/redeem.
"""

from __future__ import annotations

import hashlib
import ssl
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import SplitResult, parse_qs, urlsplit

import aiohttp
import platformdirs

from vrmi.errors import VrmiError
from vrmi.files import write_atomic

# Where this machine keeps the device credentials it was given for clinics' invitations.
DEVICES = Path(platformdirs.user_data_dir("vrmi")) / "devices"

# What aiohttp's ssl= takes from tls_for: a pinned certificate, or the CAs to verify with.
Tls = aiohttp.Fingerprint | ssl.SSLContext


@dataclass(frozen=True)
class Invitation:
    base_url: str  # https://host:port
    token: str | None
    code: str | None
    fingerprint: str | None  # the server certificate's SHA-256, hex, to pin
    invite: str | None = None  # a clinic's invitation secret, redeemed once for this device


def _fragment(url: SplitResult, key: str) -> str | None:
    values = parse_qs(url.fragment).get(key)
    return values[0] if values else None


def parse_invitation(text: str, server: str | None = None) -> Invitation:
    """An invitation link (https://HOST:PORT/join#token=...&fp=...), or a short code
    ABCD-EFGH with server= the server's address (https://HOST:PORT[#fp=...])."""
    text = text.strip()
    if "://" not in text:
        if not server:
            raise VrmiError("a short code needs --server https://HOST:PORT")
        url, code, token, invite = urlsplit(server), text.upper(), None, None
    else:
        url, code = urlsplit(text), None
        token, invite = _fragment(url, "token"), _fragment(url, "invite")
        if not token and not invite:
            raise VrmiError("invitation link has no secret (expected ...#invite=...&fp=...)")
    if url.scheme != "https" or not url.hostname:
        raise VrmiError(f"invitation: {url.scheme}://{url.hostname} is not an https:// server")
    fp = _fragment(url, "fp")
    if fp is not None and (len(fp) != 64 or any(c not in "0123456789abcdef" for c in fp.lower())):
        raise VrmiError("invitation: fp is not a hex SHA-256")
    return Invitation(f"https://{url.netloc.split('@')[-1]}", token, code, fp and fp.lower(), invite)


def tls_for(inv: Invitation, cafile: str | None = None) -> Tls:
    """What aiohttp's ssl= takes: a pinned fingerprint, a CA file, or the system's CAs."""
    if inv.fingerprint:
        return aiohttp.Fingerprint(bytes.fromhex(inv.fingerprint))
    return ssl.create_default_context(cafile=cafile)


async def redeem(inv: Invitation, tls: Tls, devices: Path | None = None) -> Invitation:
    """-> the invitation with a room token: a clinic's link or code is bound to this device
    (its credential kept under devices, default the user's data folder); the relay alone's
    code is traded at /api/redeem."""
    if inv.token:
        return inv
    async with aiohttp.ClientSession() as http:
        credential = await _device_credential(http, inv, tls, devices or DEVICES)
        if credential is None:  # the relay alone: no /api/join
            token = (await _post(http, inv, "/api/redeem", {"code": inv.code}, tls))["token"]
        else:
            token = (await _post(http, inv, "/api/device/connect", {}, tls, credential))["token"]
    return Invitation(inv.base_url, token, None, inv.fingerprint)


async def _answer(r: aiohttp.ClientResponse, inv: Invitation) -> dict:
    """The JSON of a 200, or the server's refusal in its own words."""
    if r.status != 200:
        said = await r.json(content_type=None) if r.content_type == "application/json" else None
        reason = said.get("error") if isinstance(said, dict) else None
        what = f"code {inv.code}" if inv.code else "the invitation"
        raise VrmiError(f"{what}: refused by the server ({r.status}{': ' + reason if reason else ''})")
    return await r.json()


async def _post(http: aiohttp.ClientSession, inv: Invitation, path: str, body: dict, tls: Tls,
                bearer: str | None = None) -> dict:
    headers = {"Authorization": f"Bearer {bearer}"} if bearer else {}
    async with http.post(f"{inv.base_url}{path}", json=body, ssl=tls, headers=headers) as r:
        return await _answer(r, inv)


async def _device_credential(http: aiohttp.ClientSession, inv: Invitation, tls: Tls,
                             devices: Path) -> str | None:
    """This device's credential for the invitation: kept from an earlier run, or redeemed now
    (once: a second device is refused). None when the server is the relay alone."""
    secret = inv.invite or inv.code or ""
    kept = devices / hashlib.sha256(f"{inv.base_url} {secret}".encode()).hexdigest()
    if kept.is_file():
        return kept.read_text().strip()
    body = {"invite": inv.invite} if inv.invite else {"code": inv.code}
    async with http.post(f"{inv.base_url}/api/join", json=body, ssl=tls) as r:
        if r.status == 404 and not inv.invite:
            return None  # the relay alone has no /api/join: its codes go to /api/redeem
        credential = (await _answer(r, inv))["device"]
    devices.mkdir(parents=True, exist_ok=True, mode=0o700)  # only this user reads it
    write_atomic(kept, credential.encode())
    kept.chmod(0o600)
    return credential
