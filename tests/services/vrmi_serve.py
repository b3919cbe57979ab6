"""`vrmi serve` as the operator runs it: its own process, on a free loopback port, with its
config and data folders in a temporary folder; and one HTTPS request to it that also hands
back the certificate the server showed."""

from __future__ import annotations

import http.client
import os
import queue
import socket
import ssl
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path

FINGERPRINT_LINE = "certificate sha256: "


@dataclass
class Served:
    process: subprocess.Popen
    port: int
    fingerprint: str  # as printed, colons and case removed

    def stop(self) -> None:
        self.process.terminate()
        try:
            self.process.wait(10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(10)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start(python: str | Path, home: Path, *args: str, timeout_s: float = 60.0,
          cwd: Path | None = None, env: dict[str, str] | None = None) -> Served:
    """python -m vrmi.cli serve --port FREE --no-quic ARGS, its config, data and home under
    home; returns once it has printed the certificate line and answers /api/health."""
    port = free_port()
    folders = {"HOME": home, "VRMI_CONFIG_DIR": home / "config", "XDG_DATA_HOME": home / "data",
               "XDG_CONFIG_HOME": home / "xdg-config"}
    env = {**os.environ, **(env or {}), **{k: str(v) for k, v in folders.items()}}
    process = subprocess.Popen([str(python), "-m", "vrmi.cli", "serve", "--port", str(port),
                                "--no-quic", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, env=env, cwd=cwd or home)
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in process.stdout or ()],
                     daemon=True).start()
    served = Served(process, port, "")
    deadline = time.monotonic() + timeout_s
    try:
        while not served.fingerprint:
            if process.poll() is not None:
                raise AssertionError(f"vrmi serve ended ({process.returncode}): "
                                     f"{(process.stderr or ()).read()[-2000:]}")
            try:
                line = lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"vrmi serve printed no {FINGERPRINT_LINE!r} in {timeout_s} s") from None
            if line.startswith(FINGERPRINT_LINE):
                served.fingerprint = line[len(FINGERPRINT_LINE):].strip().replace(":", "").lower()
        while not _healthy(port):
            assert time.monotonic() < deadline, "vrmi serve does not answer /api/health"
            time.sleep(0.2)
    except BaseException:
        served.stop()
        raise
    return served


def _healthy(port: int) -> bool:
    try:
        return get(port, "/api/health")[0] == 200
    except OSError:  # not listening yet
        return False


def get(port: int, path: str, host: str = "127.0.0.1") -> tuple[int, http.client.HTTPMessage, bytes, bytes]:
    """(status, headers, body, the server certificate's DER). The certificate is not checked
    here: the caller compares it with what it expects."""
    context = ssl.create_default_context()
    context.check_hostname, context.verify_mode = False, ssl.CERT_NONE
    connection = http.client.HTTPSConnection(host, port, context=context, timeout=10)
    try:
        connection.request("GET", path)
        response = connection.getresponse()
        der = connection.sock.getpeercert(binary_form=True) if connection.sock else None
        return response.status, response.headers, response.read(), der or b""
    finally:
        connection.close()
