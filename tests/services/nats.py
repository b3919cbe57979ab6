"""A throwaway NATS server from Debian's nats-server package, on a free loopback port.

Used by tests/test_clinic_broker.py and bench/clinic_broker.py. kill() and start() again
keep the port, so a test can take the broker away under running relays and bring it back.
"""

from __future__ import annotations

import shutil
import socket
import subprocess
import tempfile
import time
from pathlib import Path


def find_nats_server() -> Path | None:
    """Debian installs it in /usr/sbin, which a user's PATH may not hold."""
    found = shutil.which("nats-server") or next(
        (p for p in ("/usr/sbin/nats-server", "/usr/bin/nats-server") if Path(p).is_file()), None)
    return Path(found) if found else None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class NatsServer:
    def __init__(self, binary: Path) -> None:
        self.binary, self.port = binary, _free_port()
        self.folder = Path(tempfile.mkdtemp(prefix="vrmi-nats-"))
        self.url = f"nats://127.0.0.1:{self.port}"
        self.process: subprocess.Popen | None = None
        self.start()

    def start(self, timeout_s: float = 10.0) -> None:
        """Run it; returns once it accepts a connection and greets it as NATS does."""
        self.process = subprocess.Popen(
            [str(self.binary), "-a", "127.0.0.1", "-p", str(self.port),
             "-l", str(self.folder / "log"), "-P", str(self.folder / "pid")],
            cwd=self.folder, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.process.poll() is not None:
                break
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=1) as s:
                    if s.recv(5) == b"INFO ":
                        return
            except OSError:
                time.sleep(0.05)
        log = (self.folder / "log").read_text() if (self.folder / "log").exists() else ""
        self.kill()
        raise RuntimeError(f"nats-server did not start on port {self.port}: {log[-500:]}")

    def kill(self) -> None:
        """SIGKILL: the broker gone at once, as in a crash."""
        if self.process is not None:
            self.process.kill()
            self.process.wait()
            self.process = None

    def stop(self) -> None:
        self.kill()
        shutil.rmtree(self.folder, ignore_errors=True)
