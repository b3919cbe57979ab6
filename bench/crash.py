"""Crash: kill -9 at seeded random moments of `vrmi process`, `vrmi upload`, `vrmi patient` and
`vrmi serve`, many runs, and what each leaves behind.

    .venv/bin/python bench/crash.py [--seed 0] [--process 8] [--upload 20] [--patient 6] [--serve 5]
                                    [-o out/bench/crash.json]

Every kill is os.kill(pid, SIGKILL) of the real command's process (no shell between), so no
handler, finally or atexit of it runs.

- process: half the kills at a moment uniform over a whole run (timed by one unkilled run),
  half while the session is being written (once its `.partial` appears, within the write's
  length). Then: the session at -o is complete and readable, or absent; a `.partial` left
  beside it reads with open_session(allow_incomplete=True) (docs/session.md promises that).
  unreadable_sessions counts the runs where either fails; partials_left the runs that leave a
  `.partial` (the pipeline removes it on every failure it sees; a kill is one it cannot).
- upload: through a TCP proxy that counts the (TLS) bytes the upload sends the relay and kills
  the upload when they pass a seeded threshold, uniform over a whole upload's bytes (measured
  once, unkilled). The same command is then run again: it must complete, every blob the room
  then lists must be the calibration upload's, and it must not start from zero: it may send
  again at most what the killed run sent less its connection's overhead and 4 chunks (those in
  flight when it died). uploads_not_resumed counts the reruns that fail any of these.
- patient: a doctor watches the room; `vrmi patient` is killed while starting (a quarter of
  the kills) or at a moment within 5 s of its poses reaching the doctor. Then the relay must
  still answer /api/health, the doctor must be told the patient is offline (if it was live),
  and the next `vrmi patient` of the same invitation must reach the doctor again.
- serve: the clinic's `vrmi serve` (bench/clinic_proc.py: SQLite in its data folder, a fixed
  port, a clinician signed in over HTTPS who makes a patient and a visit per run, whose
  invitation `vrmi upload` redeems as the patient's device) is killed while the upload has a
  seeded number of its chunks on the server's disk (half the kills) or within 1 s after the
  upload said it was delivered, and started again on the same data and port. Then every
  patient, visit, device, acknowledged recording (downloaded, its SHA-256 checked) of every
  run so far, and the clinician's web session, must be there through the API; `vrmi audit
  verify` must hold with no fewer events than before the kill, each visit's audit events
  there; and the interrupted upload must resume (upload_resumed with chunks_kept in the
  server's log) and finish. serve.kept_all says all of it held.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import hashlib
import json
import os
import random
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

from clinic_proc import Clinician, ClinicProcess, add_clinician, browser, child_env, cli, store_args
from live import CLI, REPO, Server, doctor_socket, vrmi, watch
from soak import acknowledged, doctor_get, fetch_lost, percentiles, rehost, sample_session
from vrmi.recording import open_session  # (importing live put src on the path)
from vrmi.recording.session import SessionError
from vrmi.streaming import wire

CHUNK_BYTES = wire.MAX_MESSAGE  # a chunk message: header and 64 KiB


def kill9(proc: subprocess.Popen) -> bool:
    """SIGKILL proc if it is still running -> whether it was."""
    if proc.poll() is not None:
        return False
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    return True


def children(pid: int) -> list[int]:
    """The processes whose parent is pid (read before a kill: an orphan is reparented)."""
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = Path(f"/proc/{d}/stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d))
    return out


def reap_orphans(pids: list[int]) -> int:
    """Kill the children a killed command left running (ours, by pid) -> how many there were."""
    left = 0
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
            left += 1
        except ProcessLookupError:
            pass
    return left


def start_server(config: Path, log: Path, port: int | None = None) -> Server:
    """`vrmi relay` on loopback, its JSON log appended to log; a failed start says what it logged."""
    with log.open("a") as f:
        try:
            return Server("127.0.0.1", config, port=port, stderr=f)
        except RuntimeError as e:
            tail = log.read_text().strip().splitlines()[-5:]
            raise RuntimeError(f"{e}; its log ends: {tail}") from None


# --- vrmi process ---------------------------------------------------------------------------------

def inspect_session(path: Path) -> dict:
    """What a killed `vrmi process -o path` left: the session (complete, absent or unreadable) and
    any .partial (readable with allow_incomplete, or not)."""
    r: dict = {"final": "absent", "partial": None}
    partial = path.with_name(path.name + ".partial")
    if path.exists():
        try:
            s = open_session(path)
            for channel in s.blob_channels:
                s.blobs(channel)
            r["final"], r["frames"] = "complete", len(s)
        except SessionError as e:
            r["final"] = f"unreadable: {e}"
    if partial.exists():
        try:
            r["partial"] = f"readable, {len(open_session(partial, allow_incomplete=True))} frames"
        except SessionError as e:
            r["partial"] = f"unreadable ({partial.stat().st_size} bytes): {e}"
    r["unreadable"] = r["final"].startswith("unreadable") or str(r["partial"]).startswith("unreadable")
    return r


def said(stderr: str) -> dict:
    """What a command said on stderr: its last line, and whether it was one line (bad input and
    refusals should be: "vrmi CMD: error: ..." and exit status 2) or a traceback."""
    lines = [line for line in stderr.strip().splitlines() if line.strip()]
    r = {"lines": len(lines), "traceback": "Traceback (most recent call last)" in stderr,
         "last": lines[-1][-300:] if lines else ""}
    if r["traceback"]:  # the record of a failure to report
        r["text"] = stderr.strip()[-3000:]
    return r


def process_run(video: Path, out: Path, kill_after=None, options=()) -> dict:
    """One `vrmi process video -o out [options]`; kill_after(proc, t0) waits for the moment and
    returns the phase it chose, or None to let it finish."""
    for p in (out, out.with_name(out.name + ".partial")):
        p.unlink(missing_ok=True)
    t0 = time.monotonic()
    proc = vrmi("process", str(video), "-o", str(out), *options, stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE)
    phase = kill_after(proc, t0) if kill_after else None
    kids = children(proc.pid)
    killed = kill9(proc) if phase else False
    proc.wait()
    err = proc.stderr.read().decode(errors="replace").strip()
    proc.stderr.close()
    r = {"phase": phase, "killed": killed, "at_s": round(time.monotonic() - t0, 3),
         "orphans": reap_orphans(kids) if killed else 0, "rc": proc.returncode, **inspect_session(out)}
    if not killed and proc.returncode != 0:
        r["stderr"] = said(err)
    return r


def wait_partial(proc: subprocess.Popen, out: Path, t0: float) -> float | None:
    """Poll (1 ms) until `out.partial` appears -> its time since t0, or None if proc ended first."""
    partial = out.with_name(out.name + ".partial")
    while proc.poll() is None:
        if partial.exists():
            return time.monotonic() - t0
        time.sleep(0.001)
    return None


def crash_process(video: Path, work: Path, runs: int, rng: random.Random, writing_only: bool = False,
                  options=()) -> dict:
    """runs kills of `vrmi process video [options]`; writing_only: every kill while it writes the
    session (no calibration run: the write is taken to last 3 s at most)."""
    out = work / "crash.mcap"
    timing: dict = {}

    def calibrate(proc, t0):
        timing["partial_s"] = wait_partial(proc, out, t0)
        proc.wait()
        timing["total_s"] = time.monotonic() - t0
        return None

    if not writing_only:
        process_run(video, out, calibrate, options)
    write_s = timing["total_s"] - timing["partial_s"] if timing.get("partial_s") else 3.0

    def kill_at_random(proc, t0):
        if writing_only or rng.random() < 0.5:
            if wait_partial(proc, out, t0) is None:
                return "writing (ended before the .partial appeared)"
            time.sleep(rng.uniform(0, write_s))
            return "writing"
        at = rng.uniform(0, timing["total_s"])
        while proc.poll() is None and time.monotonic() - t0 < at:
            time.sleep(0.005)
        return "anytime"

    results = [process_run(video, out, kill_at_random, options) for _ in range(runs)]
    for p in (out, out.with_name(out.name + ".partial")):
        p.unlink(missing_ok=True)
    return {"runs": results, "kills": sum(r["killed"] for r in results),
            "unreadable_sessions": sum(r["unreadable"] for r in results),
            "partials_left": sum(r["partial"] is not None for r in results),
            "orphans": sum(r["orphans"] for r in results),
            "outcomes": {k: sum(1 for r in results if r["final"].split(":")[0] == k)
                         for k in ("complete", "absent", "unreadable")},
            "calibration": timing}


# --- vrmi upload ----------------------------------------------------------------------------------

class CountingProxy:
    """TCP in front of the relay: counts the bytes clients send it and, once armed, kills the
    sender with SIGKILL the moment they pass a threshold (forwarding exactly that many): a kill
    at a seeded point of an upload's progress, whatever the machine's speed."""

    def __init__(self, target_port: int):
        self.target_port, self.sent = target_port, 0
        self._armed: tuple[int, int] | None = None

    async def start(self) -> int:
        self._server = await asyncio.start_server(self._client, "127.0.0.1", 0)
        return self._server.sockets[0].getsockname()[1]

    def reset(self, kill_at: int | None = None, pid: int | None = None) -> None:
        self.sent = 0
        self._armed = (kill_at, pid) if kill_at is not None and pid is not None else None

    async def _client(self, reader, writer):
        try:
            up_r, up_w = await asyncio.open_connection("127.0.0.1", self.target_port)
        except OSError:
            writer.close()
            return
        await asyncio.gather(self._pipe(reader, up_w, True), self._pipe(up_r, writer, False))

    async def _pipe(self, src, dst, upstream: bool):
        try:
            while data := await src.read(1 << 16):
                if upstream and self._armed and self.sent + len(data) >= self._armed[0]:
                    cut, pid = self._armed[0] - self.sent, self._armed[1]
                    dst.write(data[:cut])
                    self.sent += cut
                    self._armed = None
                    os.kill(pid, signal.SIGKILL)
                    await dst.drain()
                    break
                if upstream:
                    self.sent += len(data)
                dst.write(data)
                await dst.drain()
        except (ConnectionError, OSError):
            pass
        finally:
            dst.close()

    def close(self):
        self._server.close()


async def run_upload(session: Path, invite: str, proxy: CountingProxy | None = None,
                     kill_at: int | None = None) -> dict:
    """`vrmi upload session --join invite`, killed once the proxy has forwarded kill_at bytes."""
    began = time.monotonic()
    proc = vrmi("upload", str(session), "--join", invite, "--timeout", "120",
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if proxy:
        proxy.reset(kill_at, proc.pid if kill_at is not None else None)
    out, err = await asyncio.to_thread(proc.communicate)
    return {"rc": proc.returncode, "bytes": proxy.sent if proxy else None,
            "seconds": round(time.monotonic() - began, 2), "acknowledged": acknowledged(out),
            **({"stderr": said(err)} if proc.returncode not in (0, -signal.SIGKILL) else {})}


def room_blobs(server: Server, room: dict) -> dict[str, str]:
    status, body = doctor_get(server, room["doctor_token"], "/api/room")
    return {k: v["sha256"] for k, v in json.loads(body)["blobs"].items()} if status == 200 else {}


async def crash_upload(server: Server, session: Path, runs: int, rng: random.Random) -> dict:
    port = int(server.base.rsplit(":", 1)[1])
    proxy = CountingProxy(port)
    via = f"127.0.0.1:{await proxy.start()}"
    try:
        room = await asyncio.to_thread(server.room)
        calib = await run_upload(session, rehost(room["invite"], via), proxy)
        if calib["rc"] != 0:
            raise RuntimeError(f"the calibration upload failed: {calib}")
        expected = await asyncio.to_thread(room_blobs, server, room)
        sizes = {k: v["size"] for k, v in json.loads(doctor_get(server, room["doctor_token"],
                                                                 "/api/room")[1])["blobs"].items()}
        full = calib["bytes"]
        overhead = max(0, full - sum(sizes.values()))  # TLS, WebSocket, hello, offers, chunk headers
        results = []
        for _ in range(runs):
            room = await asyncio.to_thread(server.room)
            invite = rehost(room["invite"], via)
            at = rng.randrange(1, full)
            first = await run_upload(session, invite, proxy, kill_at=at)
            stored_before = sorted(await asyncio.to_thread(room_blobs, server, room))
            again = await run_upload(session, invite, proxy)
            have = await asyncio.to_thread(room_blobs, server, room)
            lost = await asyncio.to_thread(fetch_lost, server, room["doctor_token"], expected)
            # What the killed run got across, less what a fresh connection costs anyway and the
            # chunks that were still on the way: at least that much the rerun must not send again.
            owed = max(0, first["bytes"] - overhead - 4 * CHUNK_BYTES)
            saved = full - again["bytes"]
            r = {"kill_at_bytes": at, "killed": first["rc"] == -signal.SIGKILL,
                 "acknowledged_before": first["acknowledged"], "stored_before": stored_before,
                 "rerun": again, "saved_bytes": saved, "owed_bytes": owed,
                 "complete": again["rc"] == 0 and have == expected and not lost, "lost": lost}
            r["resumed"] = r["complete"] and saved >= owed
            results.append(r)
    finally:
        proxy.close()
    return {"runs": results, "kills": sum(r["killed"] for r in results),
            "uploads_not_resumed": sum(not r["resumed"] for r in results),
            "full_upload_bytes": full, "overhead_bytes": overhead, "calibration_seconds": calib["seconds"],
            "rerun_sent_fraction": percentiles([1 - r["saved_bytes"] / full for r in results])}


# --- vrmi patient ---------------------------------------------------------------------------------

async def crash_patient(server: Server, video: Path, runs: int, rng: random.Random) -> dict:
    import aiohttp

    room = await asyncio.to_thread(server.room)
    seen: list[tuple[float, str]] = []  # (time, "pose" or the state's patient field)

    def on_control(m):
        if m.get("kind") == "state":
            seen.append((time.monotonic(), m["patient"]))

    async def first(kind: str, since: float, timeout: float) -> float | None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            hit = next((t for t, k in seen if k == kind and t >= since), None)
            if hit is not None:
                return hit - since
            await asyncio.sleep(0.02)
        return None

    def spawn():
        return vrmi("patient", "--source", str(video), "--join", room["invite"], "--loop", "--no-texture",
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    results, startup = [], None
    async with aiohttp.ClientSession() as http:
        ws = await doctor_socket(http, server.base, room)
        watcher = asyncio.create_task(watch(ws, 1e9, lambda f, a: seen.append((time.monotonic(), "pose")),
                                            on_control))
        for i in range(runs + 1):  # the last one only checks that the room accepts it again
            t0 = time.monotonic()
            proc = spawn()
            r: dict = {}
            if i < runs and startup is not None and rng.random() < 0.25:
                r["phase"], at = "starting", rng.uniform(0, startup)
                await asyncio.sleep(at)
            else:
                up = await first("pose", t0, 180)
                r["accepted_after_s"] = up
                if up is not None and startup is None:
                    startup = up
                if i == runs or up is None:
                    if i > 0:
                        results[-1]["accepted_again"] = up is not None
                    proc.terminate()
                    proc.wait(30)
                    if i == runs:
                        break
                r["phase"], at = "streaming", rng.uniform(0, 5)
                await asyncio.sleep(at)
            if i > 0 and "accepted_again" not in results[-1]:
                results[-1]["accepted_again"] = (r["phase"] == "starting"
                                                 or r.get("accepted_after_s") is not None)
            live = bool(seen) and any(k == "live" for t, k in seen if t >= t0)
            kids = children(proc.pid)
            killed_at = time.monotonic()
            r["killed"] = kill9(proc)
            r["orphans"] = reap_orphans(kids)
            r["at_s"] = round(killed_at - t0, 2)
            r["offline_after_s"] = await first("offline", killed_at, 15) if live else None
            r["offline_not_told"] = live and r["offline_after_s"] is None
            status, _ = await asyncio.to_thread(doctor_get, server, room["doctor_token"], "/api/health")
            r["relay_up"] = status == 200
            results.append(r)
        watcher.cancel()
        await ws.close()
    return {"runs": results, "kills": sum(r["killed"] for r in results),
            "relay_down": sum(not r["relay_up"] for r in results),
            "not_accepted_again": sum(not r.get("accepted_again", False) for r in results),
            "offline_not_told": sum(r["offline_not_told"] for r in results),
            "orphans": sum(r["orphans"] for r in results), "startup_s": startup}


# --- vrmi serve -----------------------------------------------------------------------------------

def wait_chunks(folder: Path, count: int, proc: subprocess.Popen) -> bool:
    """Poll (2 ms) until the blob upload in folder (the largest blob's: a smaller one may be
    whole and gone before the kill) holds count chunks on the server's disk -> True; False
    once proc (the upload) ended first."""
    while proc.poll() is None:
        try:
            if sum(n.endswith(".chunk") for n in os.listdir(folder)) >= count:
                return True
        except OSError:  # not made yet, or removed as its blob was stored
            pass
        time.sleep(0.002)
    return False


def audit_verify(server: ClinicProcess) -> tuple[bool, int]:
    """`vrmi audit verify` on the server's records -> (the chain holds, events checked)."""
    r = cli("audit", "verify", *store_args(server.data, server.database))
    m = re.match(r"(\d+) events checked", r.stdout)
    return r.returncode == 0, int(m.group(1)) if m else 0


def audit_committed(data: Path) -> int:
    """The audit events committed to the server's SQLite database now (read-only, at once:
    the moment before a kill)."""
    with contextlib.closing(sqlite3.connect(f"file:{data / 'clinic.db'}?mode=ro", uri=True)) as db:
        return db.execute("SELECT count(*) FROM audit_events").fetchone()[0]


def audit_actions(server: ClinicProcess, patient: str) -> Counter:
    """The actions of the audit events about a patient (`vrmi audit export`), counted."""
    r = cli("audit", "export", "--patient", patient, *store_args(server.data, server.database))
    return Counter(e["action"] for e in json.loads(r.stdout)["events"]) if r.returncode == 0 else Counter()


def device_credential(home: Path) -> str | None:
    """The credential the patient's device kept (its one visit) under XDG_DATA_HOME home."""
    kept = sorted((home / "vrmi" / "devices").glob("*"))
    return kept[0].read_text().strip() if kept else None


async def missing_after_restart(doctor: Clinician, made: list[dict], expected: dict[str, str]) -> list[str]:
    """What of the visits made (each with the blobs its upload was acknowledged) the restarted
    server lacks, asked as the clinician (whose web session must have survived) and as each
    patient's device; every acknowledged recording downloaded and its SHA-256 checked."""
    missing = []
    listed = {p["id"] for p in (await doctor.ok("GET", "/api/patients"))["patients"]}
    for v in made:
        if v["patient"] not in listed:
            missing.append(f"patient {v['patient']}")
        status, body = await doctor.call("GET", f"/api/visits/{v['visit']}")
        if status != 200:
            missing.append(f"visit {v['visit']} ({status})")
            continue
        for name in v["acknowledged"]:
            rec = next((r for r in body["recordings"]
                        if r["kind"] == name and r["sha256"] == expected[name]), None)
            status, data = await doctor.download(rec["id"]) if rec else (404, b"")
            if status != 200 or hashlib.sha256(data).hexdigest() != expected[name]:
                missing.append(f"recording {name} of visit {v['visit']} ({status})")
        async with doctor.http.get(doctor.at.base + "/api/device/visit", ssl=doctor.at.pin(),
                                   headers={"Authorization": f"Bearer {v['device']}"}) as r:
            if r.status != 200:
                missing.append(f"device of visit {v['visit']} ({r.status})")
    return missing


def audit_kept(server: ClinicProcess, made: list[dict], events_before: int) -> list[str]:
    """The audit trail after a restart: the chain holds, no event recorded before the kill is
    gone, and each visit's creation, invitation, device and acknowledged uploads are there."""
    holds, events = audit_verify(server)
    missing = [] if holds else ["the audit chain is broken"]
    if events < events_before:
        missing.append(f"audit events: {events} after the restart, {events_before} before the kill")
    for v in made:
        have = audit_actions(server, v["patient"])
        want = Counter({"create_patient": 1, "create_visit": 1, "issue_invitation": 1,
                        "redeem_invitation": 1, "add_recording": len(v["acknowledged"])})
        missing += [f"audit {action} of patient {v['patient']}" for action, n in want.items()
                    if have[action] < n]
    return missing


async def kill_during_upload(server: ClinicProcess, proc: subprocess.Popen, phase: str,
                             largest: tuple[str, int], rng: random.Random) -> dict:
    """Wait for the phase's moment, then kill -9 the server -> what was chosen. largest: the
    largest blob's upload id (clinic/keeper.py's upload_id) and its count of chunks."""
    r: dict = {"phase": phase}
    if phase == "uploading":
        folder, chunks = largest
        r["at_chunks"] = rng.randint(1, max(1, chunks - 1))
        if not await asyncio.to_thread(wait_chunks, server.data / "uploads" / folder,
                                       r["at_chunks"], proc):
            r["phase"] = "delivered (the upload ended before its chunks were on disk)"
    else:
        await asyncio.to_thread(proc.wait)  # a few lines of output: no pipe fills up
        r["at_s"] = round(rng.uniform(0, 1.0), 2)
        await asyncio.sleep(r["at_s"])
    r["audit_events_before"] = audit_committed(server.data)
    r["killed"] = server.proc is not None and server.proc.poll() is None
    server.kill9()
    return r


async def crash_serve(session: Path, work: Path, runs: int, rng: random.Random,
                      after_delivery: bool = False, mid_upload: bool = False) -> dict:
    """runs kills of the clinic's `vrmi serve` (SQLite in its data folder), each restarted on
    the same data and port: half of them (all with mid_upload, none with after_delivery) once
    an upload to it has a seeded number of its chunks on the server's disk, the rest within
    1 s after the upload said it was delivered. After each restart, everything acknowledged
    of every run so far must be there (missing_after_restart, audit_kept) and an interrupted
    upload must resume (the server logs upload_resumed with chunks_kept) and finish."""
    from vrmi.clinic.keeper import upload_id
    from vrmi.pipeline.upload import prepare_upload

    blobs = prepare_upload(session).blobs
    expected = {k: hashlib.sha256(v).hexdigest() for k, v in blobs.items()}
    largest = max(blobs, key=lambda k: len(blobs[k]))
    chunks = -(-len(blobs[largest]) // wire.CHUNK_SIZE)
    data, log = work / "serve-data", work / "serve.log"
    shutil.rmtree(data, ignore_errors=True)
    add_clinician(data, "ada")
    server, made, results = ClinicProcess(data, log), [], []
    try:
        async with browser() as http:
            doctor = Clinician(http, server)
            await doctor.sign_in("ada")
            for i in range(runs):
                v = await doctor.new_visit(f"CRASH-{i}")
                home = work / f"serve-device-{i}"
                shutil.rmtree(home, ignore_errors=True)
                proc = vrmi("upload", str(session), "--join", v["invite"], "--timeout", "60",
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=child_env(home))
                phase = ("uploading" if mid_upload or not after_delivery and rng.random() < 0.5
                         else "delivered")
                folder = upload_id(v["visit"], largest, expected[largest])
                r = await kill_during_upload(server, proc, phase, (folder, chunks), rng)
                results.append(r)
                began = time.monotonic()
                try:
                    server.start()
                except RuntimeError as e:
                    r["restart_s"], r["restart_error"] = None, str(e)
                    proc.kill()
                    break
                r["restart_s"] = round(time.monotonic() - began, 2)
                r["certificate_survives"] = server.fingerprint == doctor.at.fingerprint
                out, err = await asyncio.to_thread(proc.communicate)
                v["acknowledged"], v["device"] = acknowledged(out), device_credential(home)
                made.append(v)
                r.update({"acknowledged": v["acknowledged"], "upload_rc": proc.returncode,
                          "upload_said": said(err),
                          "chunks_kept": [e["chunks_kept"] for e in server.events("upload_resumed")]})
                r["missing"] = (await missing_after_restart(doctor, made, expected)
                                + await asyncio.to_thread(audit_kept, server, made, r["audit_events_before"]))
                r["resumed"] = proc.returncode == 0 and sum(r["chunks_kept"]) > 0
    finally:
        server.stop()
    return serve_summary(results)


def serve_summary(results: list[dict]) -> dict:
    done = [r for r in results if r["restart_s"] is not None]
    cut = [r for r in done if r["phase"] == "uploading"]
    return {"runs": results, "kills": sum(r["killed"] for r in results),
            "restarted": len(done), "restart_s": percentiles([r["restart_s"] for r in done], (50, 90)),
            "acknowledged": sum(len(r["acknowledged"]) for r in done),
            "missing_after_restart": sum(len(r["missing"]) for r in done),
            "interrupted_uploads": len(cut), "uploads_not_resumed": sum(not r["resumed"] for r in cut),
            # After its server's restart an upload goes on and ends well: status 0, no traceback.
            "upload_unclean_exits": sum(r["upload_rc"] != 0 or r["upload_said"]["traceback"] for r in done),
            "certificate_survives": all(r["certificate_survives"] for r in done),
            "kept_all": bool(done) and len(done) == len(results) and not any(r["missing"] for r in done)
            and not any(not r["resumed"] for r in cut)}


# --- the run --------------------------------------------------------------------------------------

async def network_parts(args, video: Path, session: Path, work: Path) -> dict:
    result = {}
    server = start_server(work / "config", work / "relay.log")
    try:
        if args.upload:
            result["upload"] = await crash_upload(server, session, args.upload, random.Random(args.seed + 1))
        if args.patient:
            result["patient"] = await crash_patient(server, video, args.patient, random.Random(args.seed + 2))
    finally:
        server.close()
    if args.serve:
        result["serve"] = await crash_serve(session, work, args.serve, random.Random(args.seed + 3))
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--output", default=str(REPO / "out/bench/crash.json"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--process", type=int, default=8, help="kills of vrmi process")
    ap.add_argument("--upload", type=int, default=20, help="kills of vrmi upload")
    ap.add_argument("--patient", type=int, default=6, help="kills of vrmi patient")
    ap.add_argument("--serve", type=int, default=5, help="kills of vrmi serve")
    ap.add_argument("--process-seconds", type=float, default=1.0,
                    help="length of the video vrmi process is killed on (a short one: more runs)")
    args = ap.parse_args()
    out = Path(args.output)
    work = out.parent / "crash-work"
    work.mkdir(parents=True, exist_ok=True)
    video, session = sample_session(out.parent / "soak-work")
    result: dict = {"seed": args.seed}
    if args.process:
        short = work / "short"
        if not (short / "video.mp4").exists():
            subprocess.run([sys.executable, "-c", CLI.format("synth"), "synth", "-o", str(short),
                            "--seconds", str(args.process_seconds)], check=True, stdout=subprocess.DEVNULL)
        result["process"] = crash_process(short / "video.mp4", work, args.process, random.Random(args.seed))
    result.update(asyncio.run(network_parts(args, video, session, work)))
    parts = [result[k] for k in ("process", "upload", "patient", "serve") if k in result]
    result = {"kills": sum(p["kills"] for p in parts),
              "unreadable_sessions": result.get("process", {}).get("unreadable_sessions"),
              "uploads_not_resumed": result.get("upload", {}).get("uploads_not_resumed"), **result}
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: ({kk: vv for kk, vv in v.items() if kk != "runs"} if isinstance(v, dict) else v)
                      for k, v in result.items()}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
