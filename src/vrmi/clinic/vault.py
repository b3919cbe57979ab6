"""Encryption at rest: the master key, and small fields sealed with AES-256-GCM.

The master key (32 bytes) comes from a key file or the VRMI_MASTER_KEY environment variable
(64 hex digits). It never encrypts data itself: each stored object has its own data key,
wrapped by the master key, and small fields (a name, a TOTP secret, a note) are sealed under
a field key derived from it. `cryptography`'s AEAD does the cipher work.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path

from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.ciphers.aead import AESGCM
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from vrmi.errors import VrmiError

KEY_ENV = "VRMI_MASTER_KEY"
NONCE = 12


class TamperedError(VrmiError):
    """Stored bytes whose authentication tag does not match: changed, or another key's."""


def _derive(master: bytes, purpose: bytes) -> bytes:
    return HKDF(algorithm=hashes.SHA256(), length=32, salt=None, info=b"vrmi " + purpose).derive(master)


class Sealer:
    """Seal and open small fields. `context` binds a sealed value to its place (table and
    column, say): a value copied into another column does not open there."""

    def __init__(self, master: bytes) -> None:
        self._aead = AESGCM(_derive(master, b"fields"))

    def seal(self, plaintext: bytes, context: str) -> bytes:
        nonce = secrets.token_bytes(NONCE)
        return nonce + self._aead.encrypt(nonce, plaintext, context.encode())

    def open(self, sealed: bytes, context: str) -> bytes:
        from cryptography.exceptions import InvalidTag

        try:
            return self._aead.decrypt(sealed[:NONCE], sealed[NONCE:], context.encode())
        except (InvalidTag, ValueError):
            raise TamperedError(f"{context}: sealed value fails its authentication tag") from None

    def seal_text(self, text: str | None, context: str) -> bytes | None:
        return None if text is None else self.seal(text.encode(), context)

    def open_text(self, sealed: bytes | None, context: str) -> str | None:
        return None if sealed is None else self.open(sealed, context).decode()


def load_master_key(key_file: str | os.PathLike | None, data_dir: str | os.PathLike) -> bytes:
    """The master key: from key_file, else VRMI_MASTER_KEY, else DATA/master.key (made 0600
    on first start)."""
    text = os.environ.get(KEY_ENV) if key_file is None else None
    where = KEY_ENV
    if text is None:
        path = Path(key_file) if key_file is not None else Path(data_dir) / "master.key"
        where = str(path)
        if key_file is None and not path.exists():
            _create_key_file(path)
        try:
            text = path.read_text()
        except OSError as e:
            raise VrmiError(f"master key {path}: {e.strerror or e}") from None
    try:
        key = bytes.fromhex(text.strip())
    except ValueError:
        key = b""
    if len(key) != 32:
        raise VrmiError(f"master key {where}: not 64 hex digits")
    return key


def _create_key_file(path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_hex(32) + "\n")
        f.flush()
        os.fsync(f.fileno())
