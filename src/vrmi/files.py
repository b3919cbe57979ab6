"""Files that appear complete or not at all."""

from __future__ import annotations

import os
import secrets
from pathlib import Path

from vrmi.errors import VrmiError


def write_atomic(path: str | os.PathLike, data: bytes, mode: int = 0o666) -> None:
    """Write data to path via a temporary file in the same folder and a rename.

    The file appears complete or not at all; on any failure the temporary file
    is removed and a VrmiError naming the path and the cause is raised. mode: as
    os.open's, less the umask (0o600 for a secret).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        # O_EXCL: never clobber someone else's file; the mode honours the umask.
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    except OSError as e:
        raise VrmiError(f"cannot write {path}: {e.strerror or e}") from e
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        if isinstance(e, OSError):
            raise VrmiError(f"cannot write {path}: {e.strerror or e}") from e
        raise
