"""A throwaway PostgreSQL cluster from Debian's postgresql package, in a temporary folder.

PostgreSQL refuses to run as root: as root, the cluster is made and run as the `postgres`
system user (the package creates it). Connections go through a Unix socket in the folder,
so nothing listens on the network.
"""

from __future__ import annotations

import glob
import os
import shutil
import subprocess
import tempfile
import uuid
from pathlib import Path

import pytest


def _bin() -> Path | None:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/pg_ctl"))
    return Path(found[-1]).parent if found else None


class Cluster:
    def __init__(self) -> None:
        bindir = _bin()
        if bindir is None:
            pytest.skip("PostgreSQL is not installed (Debian's postgresql package; make setup)")
        # Not under pytest's tmp_path: its folders are 0700 root, closed to the postgres user.
        self.bin, folder = bindir, Path(tempfile.mkdtemp(prefix="vrmi-pg-"))
        self.folder = folder
        self.data, self.socket = folder / "data", folder / "socket"
        self.socket.mkdir(parents=True)
        self._as = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []
        if self._as:
            shutil.chown(folder, "postgres")
            shutil.chown(self.socket, "postgres")
        self._run("initdb", "-D", str(self.data), "-A", "trust", "-U", "vrmi", "--no-sync")
        self._run("pg_ctl", "-D", str(self.data), "-w", "-l", str(folder / "log"),
                  "-o", f"-k {self.socket} -c listen_addresses='' -c fsync=off", "start")

    def _run(self, tool: str, *args: str) -> None:
        subprocess.run([*self._as, str(self.bin / tool), *args], check=True,
                       capture_output=True, cwd=self.folder)

    def new_database(self) -> str:
        """A fresh, empty database on the cluster -> its URL."""
        name = "t" + uuid.uuid4().hex[:12]
        self._run("createdb", "-h", str(self.socket), "-U", "vrmi", name)
        return f"postgresql://vrmi@/{name}?host={self.socket}"

    def stop(self) -> None:
        self._run("pg_ctl", "-D", str(self.data), "-m", "fast", "-w", "stop")
        shutil.rmtree(self.folder, ignore_errors=True)
