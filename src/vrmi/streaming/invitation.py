"""The patient's invitation: the link or short code it is given, how its server is trusted,
and trading a code for a token.

A link (https://HOST:PORT/join#token=T&fp=SHA256) carries the patient token and the
certificate's fingerprint in its fragment, which never reaches a server log; a short code
ABCD-EFGH is redeemed at /api/redeem for a token first.
"""

from __future__ import annotations

import ssl
from dataclasses import dataclass
from urllib.parse import SplitResult, parse_qs, urlsplit

import aiohttp

from vrmi.errors import VrmiError

# What aiohttp's ssl= takes from tls_for: a pinned certificate, or the CAs to verify with.
Tls = aiohttp.Fingerprint | ssl.SSLContext


@dataclass(frozen=True)
class Invitation:
    base_url: str  # https://host:port
    token: str | None
    code: str | None
    fingerprint: str | None  # the server certificate's SHA-256, hex, to pin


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
        url, code, token = urlsplit(server), text.upper(), None
    else:
        url, code = urlsplit(text), None
        token = _fragment(url, "token")
        if not token:
            raise VrmiError("invitation link has no token (expected ...#token=...&fp=...)")
    if url.scheme != "https" or not url.hostname:
        raise VrmiError(f"invitation: {url.scheme}://{url.hostname} is not an https:// server")
    fp = _fragment(url, "fp")
    if fp is not None and (len(fp) != 64 or any(c not in "0123456789abcdef" for c in fp.lower())):
        raise VrmiError("invitation: fp is not a hex SHA-256")
    return Invitation(f"https://{url.netloc.split('@')[-1]}", token, code, fp and fp.lower())


def tls_for(inv: Invitation, cafile: str | None = None) -> Tls:
    """What aiohttp's ssl= takes: a pinned fingerprint, a CA file, or the system's CAs."""
    if inv.fingerprint:
        return aiohttp.Fingerprint(bytes.fromhex(inv.fingerprint))
    return ssl.create_default_context(cafile=cafile)


async def redeem(inv: Invitation, tls: Tls) -> Invitation:
    """Trade a short code for a patient token."""
    if inv.token:
        return inv
    async with aiohttp.ClientSession() as http:
        async with http.post(f"{inv.base_url}/api/redeem", json={"code": inv.code}, ssl=tls) as r:
            if r.status != 200:
                raise VrmiError(f"code {inv.code}: refused by the server ({r.status})")
            token = (await r.json())["token"]
    return Invitation(inv.base_url, token, None, inv.fingerprint)
