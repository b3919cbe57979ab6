"""The clinic's tus endpoint (clinic/tus.py) over real HTTPS, on SQLite and PostgreSQL: a video
sent in parts becomes a recording of the visit with its size and SHA-256; a wrong offset,
no credential, another visit's device, a file too large or not a video are refused; a body
cut off keeps what came; HEAD after a restart answers the bytes kept; termination forgets;
the hand's length sent with a video reaches its job, whose state the device's visit shows."""

from __future__ import annotations

import asyncio
import base64
import contextlib
import hashlib
import os
import time
import tracemalloc

import aiohttp
import cv2
import numpy as np
import pytest

from test_clinic_server import Browser, add_clinician, browser_session, config, new_visit, run
from vrmi.clinic import schema, tus
from vrmi.clinic.server import ClinicServer
from vrmi.hand import HandShape, load_hand_model
from vrmi.recording import open_session

WEBM = b"\x1a\x45\xdf\xa3" + bytes(8)  # EBML's magic: how a WebM (Matroska) file begins
JPEG = b"\xff\xd8\xff\xe0" + bytes(8)
MIB = 1 << 20


def metadata(**fields: str) -> str:
    return ",".join(f"{k} {base64.b64encode(v.encode()).decode()}" for k, v in fields.items())


class Device:
    """A patient's device: the credential it redeemed, and tus requests made with it."""

    def __init__(self, server, http: aiohttp.ClientSession, credential: str | None) -> None:
        self.server, self.http, self.credential = server, http, credential
        self.pin = aiohttp.Fingerprint(bytes.fromhex(server.relay.fingerprint))

    @classmethod
    async def join(cls, server, http, invite: str) -> Device:
        secret = invite.split("#invite=")[1].split("&")[0]
        pin = aiohttp.Fingerprint(bytes.fromhex(server.relay.fingerprint))
        async with http.post(server.base_url + "/api/join", json={"invite": secret}, ssl=pin) as r:
            assert r.status == 200, await r.text()
            return cls(server, http, (await r.json())["device"])

    async def call(self, method: str, path: str, data=None, **headers: str) -> tuple[int, dict, str]:
        h = {"Tus-Resumable": tus.TUS_VERSION, **headers}
        if self.credential:
            h["Authorization"] = f"Bearer {self.credential}"
        if method == "PATCH":
            h.setdefault("Content-Type", tus.PATCH_TYPE)
        async with self.http.request(method, self.server.base_url + path, data=data, headers=h,
                                     ssl=self.pin) as r:
            assert r.headers.get("Tus-Resumable") == tus.TUS_VERSION, (method, path, r.status)
            return r.status, dict(r.headers), await r.text()

    async def create(self, size: int, kind: str = "video", filetype: str = "video/webm",
                     **more: str) -> str:
        status, headers, body = await self.call("POST", tus.PREFIX, **{
            "Upload-Length": str(size), "Upload-Metadata": metadata(
                kind=kind, filetype=filetype, filename="hand.webm", **more)})
        assert status == 201, body
        return headers["Location"]

    async def patch(self, url: str, offset: int, data) -> tuple[int, str]:
        status, headers, body = await self.call("PATCH", url, data, **{"Upload-Offset": str(offset)})
        return status, headers.get("Upload-Offset", body)

    async def offset(self, url: str) -> int | None:
        status, headers, _ = await self.call("HEAD", url)
        return int(headers["Upload-Offset"]) if status == 200 else None


async def visit_and_device(server, b, http) -> tuple[str, Device]:
    add_clinician(server, "ada")
    assert await b.sign_in("ada") == 200
    v = await new_visit(b)
    return v["visit"]["id"], await Device.join(server, http, v["invite"])


def test_a_video_in_parts_becomes_the_visits_recording(tmp_path, database_url):
    video = WEBM + os.urandom(9 * MIB)
    started: list[str] = []

    async def queued(recording_id: str, options: dict) -> None:  # in place of the job
        assert options == {}  # no hand length sent: the model's average
        started.append(recording_id)

    async def body(server, b):
        server.video_uploaded = queued
        visit_id, dev = await visit_and_device(server, b, b.http)
        status, headers, _ = await dev.call("OPTIONS", tus.PREFIX)
        assert status == 204 and headers["Tus-Version"] == "1.0.0"
        assert headers["Tus-Extension"] == "creation,termination"
        assert int(headers["Tus-Max-Size"]) == tus.MAX_VIDEO
        url = await dev.create(len(video))
        assert await dev.offset(url) == 0
        assert await dev.patch(url, 0, video[:5 * MIB]) == (204, str(5 * MIB))
        assert await dev.offset(url) == 5 * MIB
        assert (await device_visit(dev))["received"] == []  # not whole: not received
        assert (await dev.patch(url, 4 * MIB, video[4 * MIB:]))[0] == 409  # not where it is
        status, _, text = await dev.call("PATCH", url, b"x", **{"Upload-Offset": str(5 * MIB),
                                                                 "Content-Type": "text/plain"})
        assert status == 415 and "offset+octet-stream" in text
        assert await dev.patch(url, 5 * MIB, video[5 * MIB:]) == (204, str(len(video)))
        assert await dev.offset(url) == len(video)  # whole: the receipt answers the end
        status, v = await b.call("GET", f"/api/visits/{visit_id}")
        (rec,) = v["recordings"]
        assert (rec["kind"], rec["source"], rec["size"]) == ("video", "upload", len(video))
        assert rec["sha256"] == hashlib.sha256(video).hexdigest()
        assert started == [rec["id"]]
        # The page says "received" only of what the clinic lists by the SHA-256 it computed.
        assert (await device_visit(dev))["received"] == [hashlib.sha256(video).hexdigest()]
        status, data = await b.call("GET", f"/api/recordings/{rec['id']}")
        assert status == 200 and data == video
        # A photo is an upload too, of its own kind.
        photo = JPEG + os.urandom(1000)
        url = await dev.create(len(photo), "palm_photo", "image/jpeg")
        assert await dev.patch(url, 0, photo) == (204, str(len(photo)))
        status, v = await b.call("GET", f"/api/visits/{visit_id}")
        assert [r["kind"] for r in v["recordings"]] == ["video", "palm_photo"]
        assert started == [rec["id"]]  # photos start no processing
        # The same bytes again in a new upload (a photo of a still frame): whole, kept once.
        url = await dev.create(len(photo), "palm_photo", "image/jpeg")
        assert await dev.patch(url, 0, photo) == (204, str(len(photo)))
        status, v = await b.call("GET", f"/api/visits/{visit_id}")
        assert [r["kind"] for r in v["recordings"]] == ["video", "palm_photo"]

    run(tmp_path, database_url, body)


def test_refusals(tmp_path, database_url):
    async def body(server, b):
        visit_id, dev = await visit_and_device(server, b, b.http)
        url = await dev.create(1000)
        nobody = Device(server, b.http, None)
        assert (await nobody.call("HEAD", url))[0] == 401
        assert (await nobody.call("POST", tus.PREFIX, **{"Upload-Length": "1000"}))[0] == 401
        status, _, text = await dev.call("POST", tus.PREFIX, **{"Upload-Length": str(tus.MAX_VIDEO + 1)})
        assert status == 413 and "1024 MiB" in text
        status, _, text = await dev.call("POST", tus.PREFIX, **{
            "Upload-Length": "1000", "Upload-Metadata": metadata(filetype="application/pdf")})
        assert status == 415 and "not a video" in text
        assert (await dev.call("POST", tus.PREFIX, **{"Upload-Defer-Length": "1"}))[0] == 400
        status, _, text = await dev.call("POST", tus.PREFIX,
                                         **{"Upload-Length": "10", "Tus-Resumable": "0.2"})
        assert status == 412 and "1.0.0" in text
        # Another visit's device is told it does not exist.
        status, p = await b.call("POST", "/api/patients", {"reference": "MRN-2"})
        status, v2 = await b.call("POST", f"/api/patients/{p['patient']['id']}/visits", {})
        other = await Device.join(server, b.http, v2["invite"])
        assert await other.offset(url) is None
        assert (await other.call("HEAD", url))[0] == 404
        assert (await other.patch(url, 0, WEBM))[0] == 404
        assert (await other.call("DELETE", url))[0] == 404
        # Not a video: refused once its first bytes come, nothing kept.
        status, text = await dev.patch(url, 0, b"%PDF-1.7\n" + bytes(991))
        assert status == 415 and "not a video" in text
        assert await dev.offset(url) is None
        # More than the upload's length.
        url = await dev.create(100)
        assert (await dev.patch(url, 0, WEBM + bytes(200)))[0] == 413
        assert await dev.offset(url) == 0
        with server.clinic.db.session() as s:
            assert s.get(schema.Upload, url.rsplit("/", 1)[1]).visit_id == visit_id
        # Unfinished uploads a visit may hold at once: one so far, seven more, then no.
        for _ in range(tus.MAX_OPEN - 1):
            await dev.create(1000)
        status, _, text = await dev.call("POST", tus.PREFIX, **{"Upload-Length": "1000"})
        assert status == 409 and "8 unfinished uploads" in text

    run(tmp_path, database_url, body)


def test_a_cut_body_keeps_what_came_and_a_restart_answers_it(tmp_path, database_url):
    video = WEBM + os.urandom(7 * MIB)

    async def cut_off():
        yield video[:3 * MIB]
        yield video[3 * MIB:6 * MIB]
        await asyncio.sleep(0.5)
        raise ConnectionResetError("the phone lost its network")

    async def first(server, b):
        _, dev = await visit_and_device(server, b, b.http)
        url = await dev.create(len(video))
        with pytest.raises(aiohttp.ClientError):
            await dev.patch(url, 0, cut_off())
        for _ in range(50):  # the server notices the cut, then appends what came
            if await dev.offset(url) == 6 * MIB:
                break
            await asyncio.sleep(0.1)
        assert await dev.offset(url) == 6 * MIB
        return {"url": url, "device": dev.credential}

    async def again(server, b, state):
        dev = Device(server, b.http, state["device"])
        url = state["url"]
        assert await dev.offset(url) == 6 * MIB  # the chunks on disk, after a restart
        began = time.perf_counter()
        assert await dev.patch(url, 6 * MIB, video[6 * MIB:]) == (204, str(len(video)))
        print(f"resumed {len(video) - 6 * MIB} bytes in {time.perf_counter() - began:.3f} s")
        # Termination: an unfinished upload is forgotten, at once even while a PATCH of it is
        # still arriving (slowly); a whole one is the clinic's.
        url2 = await dev.create(len(video))
        assert await dev.patch(url2, 0, video[:MIB]) == (204, str(MIB))

        async def trickle():
            for i in range(MIB, 2 * MIB, 64 << 10):
                yield video[i:i + (64 << 10)]
                await asyncio.sleep(0.5)

        sending = asyncio.create_task(dev.call("PATCH", url2, trickle(), **{
            "Upload-Offset": str(MIB), "Content-Length": str(MIB)}))
        await asyncio.sleep(1)
        began = time.perf_counter()
        assert (await dev.call("DELETE", url2))[0] == 204
        assert time.perf_counter() - began < 3  # not the 8 s the trickle would take
        with contextlib.suppress(aiohttp.ClientError):
            assert (await sending)[0] == 410
        assert await dev.offset(url2) is None
        assert not (server.clinic.uploads.root / url2.rsplit("/", 1)[1]).exists()
        status, _, text = await dev.call("DELETE", url)
        assert status == 409 and "already received" in text

    run(tmp_path, database_url, first, again)


def test_every_byte_held_but_not_made_whole_is_made_whole_by_the_head(tmp_path, database_url):
    """The server stopped after an upload's last append, before it was made whole: the
    client's HEAD then answers every byte, on which tus-js-client calls the upload done and
    sends nothing more, so that HEAD makes it the visit's recording and starts its job."""
    video = WEBM + os.urandom(MIB)
    started: list[str] = []

    async def queued(recording_id: str, options: dict) -> None:  # in place of the job
        started.append(recording_id)

    async def first(server, b):
        visit_id, dev = await visit_and_device(server, b, b.http)
        url = await dev.create(len(video))
        server.clinic.uploads.append(url.rsplit("/", 1)[1], 0, video)  # as PATCH appends it
        return {"url": url, "device": dev.credential, "visit": visit_id}

    async def again(server, b, state):
        server.video_uploaded = queued
        dev = Device(server, b.http, state["device"])
        assert await dev.offset(state["url"]) == len(video)
        assert await b.sign_in("ada") == 200
        status, v = await b.call("GET", f"/api/visits/{state['visit']}")
        (rec,) = v["recordings"]
        assert rec["kind"] == "video" and rec["sha256"] == hashlib.sha256(video).hexdigest()
        assert started == [rec["id"]]
        assert await dev.offset(state["url"]) == len(video)  # the receipt answers it since
        assert started == [rec["id"]]

    run(tmp_path, database_url, first, again)


def test_upload_rate_and_memory(tmp_path, database_url):
    """The tus wire's bytes per second here (TLS, sealing, one PATCH of 64 MiB), and what the
    process allocates meanwhile (the client sends 1 MiB at a time): pieces, not the whole."""
    video = WEBM + os.urandom(64 * MIB)

    async def slices():
        for i in range(0, len(video), MIB):
            yield video[i:i + MIB]

    async def body(server, b):
        _, dev = await visit_and_device(server, b, b.http)
        url = await dev.create(len(video))
        tracemalloc.start()
        began = time.perf_counter()
        status, _, _ = await dev.call("PATCH", url, slices(), **{
            "Upload-Offset": "0", "Content-Length": str(len(video))})
        seconds = time.perf_counter() - began
        assert status == 204
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        print(f"peak allocated during the upload {peak / MIB:.1f} MiB")
        assert peak < 6 * tus.PIECE  # a piece, its sealing, the client's slices and TLS
        print(f"tus_upload_bytes_per_s {len(video) / seconds:.0f} ({database_url.split(':')[0]})")
        assert server.tus.received == len(video)

    run(tmp_path, database_url, body)


def short_video(path) -> bytes:
    """Half a second of grey frames: a real MP4, too short for a capture."""
    out = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), 30.0, (160, 120))
    for _ in range(15):
        out.write(np.full((120, 160, 3), 128, np.uint8))
    out.release()
    return path.read_bytes()


async def device_visit(dev: Device) -> dict:
    """GET /api/device/visit as the patient's page polls it."""
    async with dev.http.get(dev.server.base_url + "/api/device/visit", ssl=dev.pin,
                            headers={"Authorization": f"Bearer {dev.credential}"}) as r:
        assert r.status == 200, await r.text()
        return (await r.json())["visit"]


async def job_seen(dev: Device, count: int) -> tuple[dict, list[str]]:
    """Poll the device's visit until its count-th job has ended -> (that job, the states seen)."""
    seen: list[str] = []
    while True:
        visit = await device_visit(dev)
        assert set(visit) == {"id", "state", "protocol", "clinician", "clinic", "jobs", "received"}
        if len(visit["jobs"]) == count:
            job = visit["jobs"][-1]
            assert set(job) == {"state", "progress", "reason", "error"}  # nothing else of it
            seen.append(job["state"])
            if job["state"] in ("ready", "failed"):
                return job, seen
        await asyncio.sleep(0.2)


def test_the_hand_length_sent_with_the_video_reaches_its_job_and_the_page_sees_it(
        tmp_path, database_url, sample):
    """The typed length in the video's metadata is checked, kept with the upload and given to
    its job: the session's hand is that long. The device's visit shows the job's state while
    it runs, and a failure's reason in the clinician's words."""
    video = (sample / "video.mp4").read_bytes()
    short = short_video(tmp_path / "short.mp4")
    asked: list[dict] = []

    async def body(server, b):
        run_job = server.video_uploaded

        async def fast(recording_id: str, options: dict) -> dict:  # the texture off: seconds
            asked.append(options)
            return await run_job(recording_id, options | {"texture": False})

        server.video_uploaded = fast
        visit_id, dev = await visit_and_device(server, b, b.http)
        for kind, value, why in (("video", "12", "not a hand length (80-300 mm)"),
                                 ("video", "long", "a number of millimetres"),
                                 ("palm_photo", "187", "goes with the video")):
            status, _, text = await dev.call("POST", tus.PREFIX, **{
                "Upload-Length": "1000", "Upload-Metadata": metadata(kind=kind, hand_length_mm=value)})
            assert status == 400 and why in text and "hand_length_mm" in text, text
        url = await dev.create(len(video), filetype="video/mp4", hand_length_mm="187")
        with server.clinic.db.session() as s:
            assert s.get(schema.Upload, url.rsplit("/", 1)[1]).options == {"hand_length_mm": 187.0}
        assert await dev.patch(url, 0, video) == (204, str(len(video)))
        assert asked == [{"hand_length_mm": 187.0}]
        job, seen = await job_seen(dev, 1)
        assert job == {"state": "ready", "progress": 1.0, "reason": None, "error": None}
        assert "processing" in seen or "queued" in seen
        status, v = await b.call("GET", f"/api/visits/{visit_id}")
        (result,) = [r for r in v["recordings"] if r["source"] == "job" and r["kind"] == "session"]
        status, data = await b.call("GET", f"/api/recordings/{result['id']}")
        (tmp_path / "s.mcap").write_bytes(data)
        h = open_session(tmp_path / "s.mcap").hand_header()
        length = load_hand_model(h.side).hand_length(HandShape(h.betas, h.scale))
        assert h.scale_source == "user-hand-length" and length * 1000 == pytest.approx(187.0, abs=0.5)
        # Too short: the job fails; the page is told why, in the clinician's words.
        url = await dev.create(len(short), filetype="video/mp4")
        assert await dev.patch(url, 0, short) == (204, str(len(short)))
        job, _ = await job_seen(dev, 2)
        status, v = await b.call("GET", f"/api/visits/{visit_id}")
        clinician_sees = v["jobs"][-1]
        assert job["state"] == "failed" and job["reason"] == "too_short"
        assert job["error"] == clinician_sees["error"] and "too short (0.5 s" in job["error"]
        assert asked[-1] == {}  # none sent: the model's average

    async def main():  # run()'s minute is too short for a job on a loaded machine
        server = ClinicServer(config(tmp_path, database_url))
        await server.start()
        try:
            async with browser_session() as http:
                await asyncio.wait_for(body(server, Browser(server, http)), 240)
        finally:
            await server.stop()

    asyncio.run(main())
