"""The doctor's page against hostile or broken data from the relay (#18): a real server, a
patient's real Publisher sending what the test chooses, the page in headless Chromium. Bad
data gets a message in the page's status line and the page goes on drawing."""

from __future__ import annotations

import asyncio
import io
import json
import math
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from test_web_doctor import create_room, pytestmark, server  # noqa: F401 (fixture, skip mark)
from vrmi.hand.articulation import build_articulation
from vrmi.hand.model import HandShape
from vrmi.pipeline.handmodel import model_glb, stream_info
from vrmi.pipeline.upload import recording_blob
from vrmi.records import PoseFrame
from vrmi.streaming import wire
from vrmi.streaming.invitation import parse_invitation, tls_for
from vrmi.streaming.publisher import Publisher

DRIVER = Path(__file__).parent / "js" / "page_driver.mjs"
# Chromium's own lines about the outage a test makes (a refused socket, a failed fetch).
NETWORK = ("WebSocket", "request failed", "ERR_")


class Page:
    """The doctor page under tests/js/page_driver.mjs: wait until its stats say so."""

    def __init__(self, url: str) -> None:
        self.proc = subprocess.Popen(["node", str(DRIVER), url], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True)

    def ask(self, **request) -> dict:
        self.proc.stdin.write(json.dumps(request) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        assert line, "the page driver ended"
        got = json.loads(line)
        if "error" in got:
            shown = {k: v for k, v in (got["stats"] or {}).items() if not isinstance(v, list)}
            pytest.fail(f"{got['error']}; the page's stats: {shown}; errors: {got['pageErrors'][:5]}")
        return got

    def until(self, expr: str, timeout_s: float = 60) -> dict:
        return self.ask(until=expr, timeout_ms=int(timeout_s * 1000))["stats"]

    def drawing_on(self, since: dict) -> dict:
        """The stats once 20 more frames are rendered and a newer pose is shown than at since."""
        rendered, shown = since["rendered"] + 20, since["lastDisplayed"]
        return self.until(f"s.rendered > {rendered} && s.lastDisplayed !== {shown}")

    def errors(self) -> list[str]:
        return self.ask()["pageErrors"]

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=30)


class Patient:
    """A patient that streams what the test gives it: the real Publisher on its own loop thread,
    posing every moving joint back and forth at 30 Hz once started."""

    def __init__(self, room: dict, stream: dict) -> None:
        self.loop = asyncio.new_event_loop()
        threading.Thread(target=self.loop.run_forever, daemon=True).start()
        inv = parse_invitation(room["invite"])
        self.pub = self.call(lambda: Publisher(inv, tls_for(inv)))
        self.pub.set_stream(stream)
        self.run = asyncio.run_coroutine_threadsafe(self.pub.run(), self.loop)
        self.moving = len(stream["moving"])
        self.poses = None

    def call(self, fn):
        async def on_loop():
            return fn()
        return asyncio.run_coroutine_threadsafe(on_loop(), self.loop).result(10)

    def blob(self, name: str, data: bytes) -> None:
        """Sends a blob and waits until the relay has stored it."""
        async def send():
            await asyncio.wait_for(self.pub.publish_blob(name, data), 30)
        asyncio.run_coroutine_threadsafe(send(), self.loop).result(40)

    def start_poses(self) -> None:
        async def pose():
            for seq in range(10**9):
                a = 0.4 * math.sin(seq / 10)
                quats = np.tile([math.sin(a / 2), 0, 0, math.cos(a / 2)], (self.moving, 1))
                self.pub.publish_pose(wire.WirePose(seq, self.pub.clock_us(), True, 1.0,
                                                    np.array([0.0, 0.05, 0.45]), quats))
                await asyncio.sleep(1 / 30)
        self.poses = asyncio.run_coroutine_threadsafe(pose(), self.loop)

    def stop(self) -> None:
        if self.poses:
            self.poses.cancel()
        self.call(self.pub.stop)
        self.run.result(10)
        self.loop.call_soon_threadsafe(self.loop.stop)


@pytest.fixture
def hand(right_hand):
    """(the hand's stream as its hello gives it, its GLB)."""
    stream = stream_info(right_hand, build_articulation(right_hand), 30.0)
    return stream, model_glb(right_hand, HandShape(np.zeros(right_hand.num_betas)))


def webp(size: tuple[int, int], lossless: bool = False) -> bytes:
    """One colour over the whole image: tiny when lossless, however many pixels it declares."""
    out = io.BytesIO()
    Image.new("RGB", size, (30, 60, 230)).save(out, "WEBP", quality=50, lossless=lossless, method=0)
    return out.getvalue()


def only_reported(errors: list[str], *expected: str) -> list[str]:
    """The page's errors that are neither the network's nor messages the page gave on purpose."""
    return [e for e in errors if not any(s in e for s in (*NETWORK, *expected))]


def test_joint_names_that_are_no_bones_are_ignored_and_the_hand_still_moves(server, hand):  # noqa: F811
    """A hello naming joints the GLB has no bone for ("__proto__", "constructor", a plain wrong
    name): their rotations are skipped, the page says which, the other bones move on."""
    stream, glb = hand
    stream = {**stream, "joint_names": list(stream["joint_names"])}
    bad = ["__proto__", "constructor", "no such bone"]
    for k, name in zip(stream["moving"][5:8], bad):
        stream["joint_names"][k] = name
    room = create_room(server)
    patient = Patient(room, stream)
    page = Page(room["doctor_link"])
    try:
        patient.blob("model", glb)
        patient.start_poses()
        before = page.until("s.modelLoads > 0 && s.received > 10 && s.lastDisplayed !== null")
        after = page.drawing_on(before)
        errors = page.errors()
    finally:
        page.close()
        patient.stop()
    assert before["bones"] == len(stream["moving"]) - 3
    assert not np.allclose(before["boneQuats"], after["boneQuats"], atol=1e-4), "the other bones did not move"
    said = f"model: 3 joint names are not bones of the GLB, ignored: {', '.join(map(json.dumps, bad))}"
    assert said in after["status"], after["status"]
    assert only_reported(errors, said) == []


def test_a_huge_texture_is_refused_from_its_header_and_the_hand_keeps_its_own(server, hand):  # noqa: F811
    """A 5000x5000 WebP (lossless, one colour: 38 bytes, 100 MB decoded; 16k² would take a
    gigabyte, and the tab) is refused before it is decoded: the hand wears the texture it had."""
    stream, glb = hand
    room = create_room(server)
    patient = Patient(room, stream)
    page = Page(room["doctor_link"])
    try:
        patient.blob("model", glb)
        patient.blob("texture", webp((256, 256)))
        patient.start_poses()
        first = page.until("s.modelLoads > 0 && s.textureInfo !== null && s.received > 5")
        huge = webp((5000, 5000), lossless=True)
        patient.blob("texture", huge)
        after = page.until("s.error !== null", timeout_s=20)
        later = page.drawing_on(after)
        errors = page.errors()
    finally:
        page.close()
        patient.stop()
    assert len(huge) < 100
    assert first["textureInfo"]["width"] == 256
    assert later["textureInfo"] == first["textureInfo"] and later["textureSha"] == first["textureSha"]
    said = "texture: 5000x5000 pixels, refused (at most 4096x4096)"
    assert said in later["status"], later["status"]
    assert only_reported(errors, said) == []


class Outage:
    """A TCP proxy in front of the relay that the test cuts and restores, as a network does:
    cutting closes every connection through it and refuses new ones. up_rate (bytes a second,
    None: as fast as it goes) paces what the clients send, as a slow uplink does."""

    def __init__(self, loop: asyncio.AbstractEventLoop, port: int) -> None:
        self.loop, self.port, self.down, self.writers = loop, port, False, set()
        self.up_rate: float | None = None
        self.listener = asyncio.run_coroutine_threadsafe(
            asyncio.start_server(self._pipe, "127.0.0.1", 0), loop).result(10)
        self.url_port = self.listener.sockets[0].getsockname()[1]

    async def _pipe(self, reader, writer) -> None:
        if self.down:
            writer.close()
            return
        up_reader, up_writer = await asyncio.open_connection("127.0.0.1", self.port)
        self.writers |= {writer, up_writer}

        async def pump(src, dst, paced=False):
            try:
                while data := await src.read(65536):
                    step = 1024 if paced and self.up_rate else len(data)
                    for i in range(0, len(data), step):
                        dst.write(data[i:i + step])
                        await dst.drain()
                        if paced and self.up_rate:
                            await asyncio.sleep(step / self.up_rate)
            except (ConnectionError, OSError):
                pass
            finally:
                dst.close()
        await asyncio.gather(pump(reader, up_writer, paced=True), pump(up_reader, writer))

    def cut(self) -> None:
        def close_all():
            self.down = True
            for w in self.writers:
                w.close()
            self.writers.clear()
        self.loop.call_soon_threadsafe(close_all)

    def restore(self) -> None:
        self.loop.call_soon_threadsafe(setattr, self, "down", False)

    def close(self) -> None:
        self.cut()
        self.loop.call_soon_threadsafe(self.listener.close)


def test_a_reconnect_loads_what_changed_meanwhile_and_only_that(server, hand, right_hand):  # noqa: F811
    """The relay closes a doctor too slow to read its messages (a new-recording notice may be
    lost): on any reconnect the page takes the room's state anew, loads the recording that
    came while it was away, and does not load again the model it has (a reconnecting slow
    doctor must not fetch every blob again)."""
    stream, glb = hand
    moving = build_articulation(right_hand).moving_joints
    quats = np.tile([0.0, 0.0, 0.0, 1.0], (right_hand.num_joints, 1))

    def recording(n):
        return recording_blob([PoseFrame(i, i / 30, True, 1.0, quats, np.array([0.0, 0.05, 0.45]))
                               for i in range(n)], moving)

    room = create_room(server)
    patient = Patient(room, stream)
    outage = Outage(patient.loop, server.port)
    page = Page(room["doctor_link"].replace(f":{server.port}/", f":{outage.url_port}/"))
    try:
        patient.blob("model", glb)
        patient.blob("recording", recording(30))
        page.until("s.server === 'connected' && s.modelLoads === 1 && s.recordingFrames === 30")
        outage.cut()
        page.until("s.server !== 'connected'")
        patient.blob("recording", recording(60))  # straight to the relay, while the page is cut off
        outage.restore()
        back = page.until("s.server === 'connected' && s.recordingFrames === 60", timeout_s=30)
        back = page.until(f"s.rendered > {back['rendered'] + 30}")  # time for a model load, were one begun
        errors = page.errors()
    finally:
        page.close()
        outage.close()
        patient.stop()
    assert back["modelLoads"] == 1, "the model the page had was loaded again"
    assert back["error"] is None, back["error"]
    assert only_reported(errors) == []


def image_headers(*images: bytes) -> list[dict]:
    """images.js's imageHeader of each, through tests/js/wire_check.mjs."""
    items = [{"hex": data.hex(), "as": "image"} for data in images]
    r = subprocess.run(["node", str(DRIVER.parent / "wire_check.mjs")], input=json.dumps(items),
                       capture_output=True, text=True, timeout=60, check=True)
    return json.loads(r.stdout)


def encoded(size: tuple[int, int], fmt: str, mode: str = "RGB", **options) -> bytes:
    out = io.BytesIO()
    Image.new(mode, size, 128).save(out, fmt, **options)
    return out.getvalue()


def test_image_sizes_are_read_from_the_header_as_pil_wrote_them():
    """WebP (lossy VP8, lossless VP8L, extended VP8X with alpha), PNG and JPEG (baseline,
    progressive, behind an EXIF segment): the page reads the size PIL wrote, and refuses past
    4096 on a side or past 16 MiB (imageHeader, before createImageBitmap decodes anything)."""
    exif = Image.Exif()
    exif[0x010E] = "x" * 3000  # ImageDescription: a long APP1 segment before the frame header
    cases = [
        ((4096, 3), encoded((4096, 3), "WEBP", quality=50), "image/webp"),
        ((3, 4096), encoded((3, 4096), "WEBP", lossless=True), "image/webp"),
        ((300, 200), encoded((300, 200), "WEBP", "RGBA", quality=50), "image/webp"),
        ((4096, 4096), encoded((4096, 4096), "PNG", "L"), "image/png"),
        ((640, 480), encoded((640, 480), "JPEG"), "image/jpeg"),
        ((641, 479), encoded((641, 479), "JPEG", progressive=True), "image/jpeg"),
        ((17, 33), encoded((17, 33), "JPEG", exif=exif.tobytes()), "image/jpeg"),
    ]
    got = image_headers(*(data for _, data, _ in cases))
    for (size, _, mime), header in zip(cases, got):
        assert header == {"type": mime, "width": size[0], "height": size[1]}
    padded = encoded((8, 8), "PNG") + bytes(16 * 2**20)  # a small image, 16 MiB after its end
    refused = image_headers(encoded((4097, 1), "PNG"), encoded((1, 4097), "WEBP", lossless=True),
                            encoded((5000, 8), "JPEG"), padded, b"GIF89a" + bytes(20),
                            b"RIFF\0\0\0\0WEBPVP8 ", b"\xff\xd8\xff\xda" + bytes(8))
    assert all(r["imageError"] for r in refused), refused
    assert [r["error"] for r in refused] == [
        "image: 4097x1 pixels, refused (at most 4096x4096)",
        "image: 1x4097 pixels, refused (at most 4096x4096)",
        "image: 5000x8 pixels, refused (at most 4096x4096)",
        f"image: {len(padded)} bytes, refused (at most {16 * 2**20})",
        "image: not a WebP, JPEG or PNG image",
        "image: image/webp with no size in its header",
        "image: image/jpeg with no size in its header",
    ]


def test_the_page_decoders_take_a_seeded_fuzz_run():
    """tests/js/fuzz_wire.mjs for 3 s from seed 18 (make bench runs it longer): every decoder
    of the page returns a valid value or throws its own error, on every input."""
    fuzz = DRIVER.parent / "fuzz_wire.mjs"
    r = subprocess.run(["node", str(fuzz), "--seconds", "3", "--seed", "18", "--json"],
                       capture_output=True, text=True, timeout=120)
    got = json.loads(r.stdout)
    assert got["failures"] == 0 and r.returncode == 0, r.stderr
    assert got["per_target_min"] >= 100 and got["inputs"] >= 12 * 100
