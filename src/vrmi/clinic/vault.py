"""Encryption at rest: the master key, and small fields sealed with AES-256-GCM.

The master key (32 bytes) comes from a key file or the VRMI_MASTER_KEY environment variable
(64 hex digits); `check_master_key` refuses, at start, one that is not the data folder's.
It never encrypts data itself: each stored object has its own data key, wrapped by a key
derived from it (`vrmi.clinic.objects`), and small fields (a name, a TOTP secret, a note) are
sealed under a field key derived from it. `cryptography`'s AEAD does the cipher work.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.ciphers.aead import AESGCM
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from vrmi.errors import VrmiError
from vrmi.files import write_atomic

KEY_ENV = "VRMI_MASTER_KEY"
NONCE = 12
# Sealed in DATA/keycheck at first start; a key that cannot open it is not this clinic's.
_KEYCHECK = b"vrmi: the master key of this clinic's data"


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


def check_master_key(data_dir: str | os.PathLike, key: bytes) -> None:
    """Refuse a master key other than the one the data folder was first started with:
    DATA/keycheck holds a constant sealed under a key derived from it (made on first start,
    0600, the folder 0700)."""
    path = Path(data_dir) / "keycheck"
    aead = AESGCM(_derive(key, b"keycheck"))
    try:
        sealed = path.read_bytes()
    except FileNotFoundError:
        nonce = secrets.token_bytes(NONCE)
        _write_private(path, nonce + aead.encrypt(nonce, _KEYCHECK, b"keycheck"))
        return
    except OSError as e:
        raise VrmiError(f"master key check {path}: {e.strerror or e}") from None
    try:
        opened = aead.decrypt(sealed[:NONCE], sealed[NONCE:], b"keycheck")
    except (InvalidTag, ValueError):
        opened = b""
    if opened != _KEYCHECK:
        raise VrmiError("master key: it does not open this clinic's data (was it changed?)")


def _write_private(path: Path, data: bytes) -> None:
    """data at path, 0600, whole or not at all, in a folder made 0700."""
    try:
        make_private_dir(path.parent)
        write_atomic(path, data, 0o600)  # a VrmiError of its own on failure
        fsync_dir(path.parent)
    except OSError as e:
        raise VrmiError(f"cannot write {path}: {e.strerror or e}") from None


def make_private_dir(path: Path) -> None:
    """path and any missing folder above it, each made 0700."""
    if not path.is_dir():
        make_private_dir(path.parent)
        path.mkdir(mode=0o700, exist_ok=True)
        fsync_dir(path.parent)


def fsync_dir(path: Path) -> None:
    # A rename or unlink is durable only once its folder is.
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _create_key_file(path: Path) -> None:
    make_private_dir(path.parent)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_hex(32) + "\n")
        f.flush()
        os.fsync(f.fileno())
