"""`vrmi serve` as a subprocess, and a clinician signed in to it over HTTPS: what the benches
(bench/crash.py, bench/clinic.py) and the tests of restarts, server instances and backups
drive. The server is this checkout's `vrmi serve` (bench/live.py's vrmi), its JSON log
appended to a file; the clinician is aiohttp with a cookie jar and the server's certificate
pinned by the fingerprint the server printed, as the doctor's page holds a session.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
from pathlib import Path
from typing import Any

import aiohttp

from live import REPO, vrmi

PASSWORD = "correct horse battery staple"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def child_env(home: Path | None = None) -> dict[str, str]:
    """This checkout's code; home: the XDG_DATA_HOME where a patient's device keeps its
    credentials (one per simulated device)."""
    env = {"PATH": "/usr/bin:/bin:/usr/sbin", "PYTHONPATH": str(REPO / "src"),
           "HOME": os.environ.get("HOME", "/tmp")}
    if home is not None:
        env["XDG_DATA_HOME"] = str(home)
    return env


def store_args(data: Path, database: str | None = None, master_key_file: Path | None = None) -> list[str]:
    """The options naming a clinic's records, as `vrmi serve`, `clinician` and `audit` take them."""
    return ["--data", str(data), *(["--database", database] if database else []),
            *(["--master-key-file", str(master_key_file)] if master_key_file else [])]


def cli(*args: str, stdin: str | None = None, timeout_s: float = 120) -> subprocess.CompletedProcess:
    """One `vrmi ...` command to its end -> its status, stdout and stderr (text)."""
    proc = vrmi(*args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                text=True, env=child_env())
    out, err = proc.communicate(stdin, timeout=timeout_s)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def add_clinician(data: Path, username: str, database: str | None = None, admin: bool = False,
                  password: str = PASSWORD) -> None:
    """`vrmi clinician add USERNAME --name "Dr USERNAME" --password-stdin` on the records."""
    r = cli("clinician", "add", username, "--name", f"Dr {username.title()}", "--password-stdin",
            *(["--admin"] if admin else []), *store_args(data, database), stdin=password + "\n")
    if r.returncode != 0:
        raise RuntimeError(f"vrmi clinician add {username}: {r.stderr.strip()}")


class ClinicProcess:
    """`vrmi serve --data DATA --port PORT --no-quic [--database URL] [--broker URL]
    [--master-key-file FILE]`, started at once. A fixed port (default a free one, kept for
    restarts) and the same data: a restart is the same server to its clients."""

    def __init__(self, data: Path, log: Path, port: int | None = None, database: str | None = None,
                 broker: str | None = None, master_key_file: Path | None = None,
                 preexec_fn=None) -> None:
        self.data, self.log, self.port = data, log, port or free_port()
        self.database, self.broker, self.master_key_file = database, broker, master_key_file
        self.preexec_fn = preexec_fn  # run in the child before it starts (a resource limit)
        self.proc: subprocess.Popen | None = None
        self.base = self.fingerprint = ""
        self.start()

    def args(self) -> list[str]:
        return ["--port", str(self.port), "--no-quic", *store_args(self.data, self.database,
                                                                  self.master_key_file),
                *(["--broker", self.broker] if self.broker else [])]

    def start(self) -> None:
        """Start it; returns once it has printed its address and certificate (it listens then).
        A server that ends first raises RuntimeError with the end of its log."""
        self.log_offset = self.log.stat().st_size if self.log.exists() else 0
        with self.log.open("a") as err:
            self.proc = vrmi("serve", *self.args(), stdout=subprocess.PIPE, stderr=err, text=True,
                             env=child_env(), preexec_fn=self.preexec_fn)
        assert self.proc.stdout is not None
        said = {}
        for line in self.proc.stdout:
            key, _, value = line.strip().partition(": ")
            said[key] = value
            if "certificate sha256" in said:
                break
        if "clinic" not in said or "certificate sha256" not in said:
            self.proc.wait(30)
            tail = self.log.read_text()[self.log_offset:].strip().splitlines()[-3:]
            raise RuntimeError(f"vrmi serve did not start (status {self.proc.returncode}): {tail}")
        self.base, self.fingerprint = said["clinic"].rstrip("/"), said["certificate sha256"]

    def events(self, name: str, since_start: bool = True) -> list[dict[str, Any]]:
        """The server's JSON log lines of this event (since its latest start, or all)."""
        text = self.log.read_text()[self.log_offset if since_start else 0:]
        found = []
        for line in text.splitlines():
            try:
                e = json.loads(line)
            except ValueError:
                continue
            if isinstance(e, dict) and e.get("event") == name:
                found.append(e)
        return found

    def kill9(self) -> None:
        """SIGKILL: no handler, finally or atexit of the server runs."""
        if self.proc is not None and self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
        self.wait()

    def stop(self) -> None:
        """SIGINT, as Ctrl-C: the server closes its rooms and database."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.wait()

    def wait(self) -> None:
        if self.proc is not None:
            self.proc.wait()
            if self.proc.stdout is not None:
                self.proc.stdout.close()
            self.proc = None

    def pin(self) -> aiohttp.Fingerprint:
        return aiohttp.Fingerprint(bytes.fromhex(self.fingerprint))

    def ws_url(self, path: str) -> str:
        return "wss://" + self.base.split("://", 1)[1] + path


def browser() -> aiohttp.ClientSession:
    # unsafe: the jar keeps cookies of an IP address (the server is 127.0.0.1).
    return aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True))


class Clinician:
    """A clinician's browser on one server: its session cookie in the jar, the CSRF value
    it was answered. at: the server it talks to now (another instance shares the session)."""

    def __init__(self, http: aiohttp.ClientSession, at: ClinicProcess) -> None:
        self.http, self.at, self.csrf = http, at, ""

    async def call(self, method: str, path: str, body: dict | None = None) -> tuple[int, Any]:
        """-> (status, the JSON answer or the bytes)."""
        async with self.http.request(method, self.at.base + path, json=body, ssl=self.at.pin(),
                                     headers={"X-Vrmi-CSRF": self.csrf}) as r:
            data = await r.json() if r.content_type == "application/json" else await r.read()
            return r.status, data

    async def ok(self, method: str, path: str, body: dict | None = None, status: int = 200) -> Any:
        got, data = await self.call(method, path, body)
        if got != status:
            raise RuntimeError(f"{method} {path}: {got} {data!r:.300}")
        return data

    async def sign_in(self, username: str, password: str = PASSWORD) -> None:
        body = await self.ok("POST", "/api/signin", {"username": username, "password": password})
        self.csrf = body["csrf"]

    async def new_visit(self, reference: str) -> dict[str, Any]:
        """A new patient and a visit of theirs -> {patient, visit, invite, code}."""
        p = (await self.ok("POST", "/api/patients", {"reference": reference}, 201))["patient"]
        v = await self.ok("POST", f"/api/patients/{p['id']}/visits", {}, 201)
        return {"patient": p["id"], "visit": v["visit"]["id"], "invite": v["invite"], "code": v["code"]}

    async def recordings(self, visit_id: str) -> list[dict[str, Any]]:
        return (await self.ok("GET", f"/api/visits/{visit_id}"))["recordings"]

    async def download(self, recording_id: str) -> tuple[int, Any]:
        return await self.call("GET", f"/api/recordings/{recording_id}")
