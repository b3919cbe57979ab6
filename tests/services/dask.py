"""A throwaway Dask cluster on loopback: `dask scheduler` and `vrmi worker` processes, every
connection mutual TLS under one certificate a throwaway CA issued (services/certificates.py).

Used by tests/test_clinic_jobs.py and bench/clinic_jobs.py. kill(name) is SIGKILL: the
worker gone at once, as in a crash.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from services.certificates import issue
from vrmi.clinic.pools import DaskTls

SRC = Path(__file__).resolve().parents[2] / "src"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class DaskCluster:
    def __init__(self) -> None:
        self.folder = Path(tempfile.mkdtemp(prefix="vrmi-dask-"))
        # A throwaway CA and one certificate it issued, for the scheduler and every worker
        # alike (no extended key usage: both ends of mutual TLS may present it).
        ca, cert, key = issue(self.folder, ("127.0.0.1", "localhost"))
        self.tls = DaskTls(ca, cert, key)
        self.address = f"tls://127.0.0.1:{_free_port()}"
        self.workers: dict[str, subprocess.Popen] = {}
        self.env = {**os.environ, "PYTHONPATH": f"{SRC}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
        port = self.address.rsplit(":", 1)[1]
        self.scheduler = self._spawn("scheduler", [
            str(Path(sys.executable).with_name("dask")), "scheduler", "--host", "127.0.0.1",
            "--port", port, "--protocol", "tls", "--no-dashboard", "--tls-ca-file", str(ca),
            "--tls-cert", str(cert), "--tls-key", str(key)])
        self._wait_port(int(port), self.scheduler, "scheduler")

    def _tls_flags(self) -> list[str]:
        return ["--dask-ca", str(self.tls.ca), "--dask-cert", str(self.tls.cert),
                "--dask-key", str(self.tls.key)]

    def _spawn(self, name: str, argv: list[str]) -> subprocess.Popen:
        log = open(self.folder / f"{name}.log", "wb")
        try:
            return subprocess.Popen(argv, cwd=self.folder, env=self.env, stdin=subprocess.DEVNULL,
                                    stdout=log, stderr=subprocess.STDOUT)
        finally:
            log.close()

    def _wait_port(self, port: int, process: subprocess.Popen, name: str, timeout_s: float = 30) -> None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and process.poll() is None:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                return
            except OSError:
                time.sleep(0.1)
        raise RuntimeError(f"dask {name} did not start: {self.log(name)[-800:]}")

    def log(self, name: str) -> str:
        path = self.folder / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def add_worker(self, name: str) -> None:
        """`vrmi worker` as its own process; it joins the scheduler when its imports are done
        (the test's client waits for it)."""
        self.workers[name] = self._spawn(name, [
            sys.executable, "-m", "vrmi.cli", "worker", "--scheduler", self.address, "--name", name,
            "--work-dir", str(self.folder / name), *self._tls_flags()])

    def kill(self, name: str) -> None:
        process = self.workers.pop(name)
        process.send_signal(signal.SIGKILL)
        process.wait()

    def stop(self) -> None:
        for name in list(self.workers):
            self.kill(name)
        self.scheduler.kill()
        self.scheduler.wait()
        shutil.rmtree(self.folder, ignore_errors=True)
