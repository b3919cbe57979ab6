"""vrmi patient fuses the skin texture live and sends it as it improves (issue 4): pacing
and failures with a fake fuser, then on a real server over real sockets, tracking the
synthetic sample (palm, then back)."""

from __future__ import annotations

import asyncio
import hashlib
import os
import subprocess
import sys
import time
import types
from concurrent.futures import Future

import aiohttp
import numpy as np
import pytest

import vrmi.texture
from test_streaming_patient import args_for, connects, images  # noqa: F401  (fixtures)
from test_streaming_server import auth, doctor, new_room, serve, tls  # noqa: F401  (tls: fixture)
from vrmi.cli import patient
from vrmi.pipeline import live
from vrmi.pipeline.live_texture import LiveTexture
from vrmi.pipeline.transmission import MAX_TEXTURE_BYTES
from vrmi.records import PoseFrame
from vrmi.streaming import wire
from vrmi.texture import FusionOptions, formats


class FakeFuser:
    """A BackgroundFuser whose coverage the test sets (or makes fail); 64² results."""

    made: list[FakeFuser] = []
    fail: Exception | None = None

    def __init__(self, *args, **kw):
        self.total, self.closed = 0.0, False
        FakeFuser.made.append(self)

    def add(self, *args):
        return False

    def coverage(self):
        if self.fail:
            raise self.fail
        return {"total": self.total}

    def confidence(self):
        return np.tile(np.arange(0, 256, 4, dtype=np.uint8), (64, 1))

    def texture(self):
        return np.zeros((64, 64, 3), np.uint8)

    def results(self, *names):
        return tuple(getattr(self, name)() for name in names)

    def close(self):
        self.closed = True


class FakeModel:
    def rest(self, shape):
        return None


@pytest.fixture
def fake_fuser(monkeypatch):
    FakeFuser.made.clear()
    monkeypatch.setattr(vrmi.texture, "BackgroundFuser", FakeFuser)
    return FakeFuser.made


def stored(data):
    done = Future()
    done.set_result(None)
    return done


def test_updates_wait_for_a_coverage_gain_and_an_interval(fake_fuser, monkeypatch):
    import vrmi.pipeline.live_texture as st

    monkeypatch.setattr(st, "CHECK_S", 0.0)
    sent = []
    lt = LiveTexture(FakeModel(), None, np.eye(3), 64, 64, lambda d: sent.append(d) or stored(d),
                     min_interval_s=0.3)
    frame, quats = np.zeros((64, 64, 3), np.uint8), np.zeros((21, 4))

    def offer(total, pause=0.0):
        time.sleep(pause)
        fake_fuser[0].total = total
        lt.add(frame, quats, np.zeros(3), time.monotonic())
        lt.settle(5)  # the check it may have started
        return len(sent)

    lt.settle(5)  # the fuser is built off the caller's thread
    assert offer(0.02) == 0  # under MIN_GAIN
    assert offer(0.10) == 1
    assert offer(0.30) == 1  # a gain, but within min_interval_s of the last update
    assert offer(0.30, pause=0.35) == 2
    assert offer(0.32, pause=0.35) == 2  # too small a gain
    lt.finish(5)
    assert len(sent) == 3 and lt.coverage_sent == 0.32  # the end: any gain
    lt.finish(5)
    assert len(sent) == 3
    img = formats.decode(sent[-1])
    assert img.shape == (64, 64, 4) and abs(int(img[0, 40, 3]) - 160) <= 2  # confidence in alpha
    lt.close()
    assert fake_fuser[0].closed


def test_a_refused_update_is_due_again_after_a_pause(fake_fuser, monkeypatch):
    """The relay refused an update (its memory was full): it was not delivered, so it goes
    again without a new gain in coverage, but not before REFUSED_RETRY_S after the refusal;
    at the stream's end a refused update goes again at once."""
    import vrmi.pipeline.live_texture as st
    from vrmi.streaming.errors import BlobRefused

    monkeypatch.setattr(st, "CHECK_S", 0.0)
    monkeypatch.setattr(st, "REFUSED_RETRY_S", 0.6)

    def refused(data):
        done = Future()
        done.set_exception(BlobRefused("the texture was refused"))
        return done

    def live(answers):
        sent = []
        lt = LiveTexture(FakeModel(), None, np.eye(3), 64, 64,
                         lambda d: sent.append(d) or answers[len(sent) - 1](d), min_interval_s=0.3)
        lt.settle(5)
        return lt, sent

    frame, quats = np.zeros((64, 64, 3), np.uint8), np.zeros((21, 4))

    def offer(lt, sent, pause=0.0):
        time.sleep(pause)
        fake_fuser[-1].total = 0.10
        lt.add(frame, quats, np.zeros(3), time.monotonic())
        lt.settle(5)
        return len(sent)

    lt, sent = live([refused, refused, stored])
    counts = [offer(lt, sent, pause) for pause in (0.0, 0.35, 0.35, 0.35, 0.35, 0.7)]
    # refused; past min_interval_s but within REFUSED_RETRY_S; again (refused); within it;
    # again (stored); delivered, so no gain and no update.
    assert counts == [1, 1, 2, 2, 3, 3] and lt.coverage_sent == 0.10
    lt, sent = live([refused, stored])
    assert offer(lt, sent) == 1
    lt.finish(5)
    assert len(sent) == 2


def test_a_fusion_failure_stops_the_texture_not_the_stream(fake_fuser, images, connects,  # noqa: F811
                                                           monkeypatch, capsys):
    class Tracker:  # the shape fitted at once, the hand tracked in every frame
        def __init__(self, *args, **kw):
            self.art = types.SimpleNamespace(moving_joints=np.arange(16))
            self.fitter = types.SimpleNamespace(model=FakeModel(), art=self.art, shape=None)
            self.shape_fitted, self.steps = True, 0

        def step(self, image, t):
            self.steps += 1
            pose = PoseFrame(self.steps - 1, t, True, 0.9, np.zeros((21, 4)), np.zeros(3))
            return pose, self.steps == 1

        def close(self):
            pass

    monkeypatch.setattr(live, "LiveTracker", Tracker)
    monkeypatch.setattr(live, "stream_info", lambda *a: {})
    monkeypatch.setattr(live, "model_glb", lambda *a: b"glb")
    monkeypatch.setattr(FakeFuser, "fail", RuntimeError("extract_view: no texels\n  (details)"))
    assert asyncio.run(asyncio.wait_for(patient._main(args_for(images)), 20)) == 0
    err = capsys.readouterr().err
    assert err.count("texture fusion failed") == 1, err
    assert ("patient: texture fusion failed: RuntimeError: extract_view: no texels; the poses go "
            "on without texture updates") in err
    assert fake_fuser[0].closed
    # --no-texture: no fusion at all.
    asyncio.run(asyncio.wait_for(patient._main(args_for(images, no_texture=True)), 20))
    assert len(fake_fuser) == 1


async def patient_run(server, http, pin, sample, *extra: str, duration: float):
    """`vrmi patient` on the looped sample for duration s, a doctor watching: -> (its exit
    status and output, the model and texture blobs as fetched when announced, in order)."""
    room = await new_room(server, http, pin)
    ws = await doctor(server, http, pin, room["doctor_token"])
    env = {**os.environ, "VRMI_INVITATION": room["invite"]}
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "vrmi.cli.__main__", "patient", "--source", str(sample / "video.mp4"),
        "--intrinsics", str(sample / "intrinsics.json"), "--hand-length-mm", "182", "--loop",
        "--duration", str(duration), *extra, env=env, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT)
    blobs: list[tuple[str, bytes]] = []

    async def watch():
        while True:
            msg = await ws.receive()
            if msg.type != aiohttp.WSMsgType.BINARY:
                return
            if wire.message_type(msg.data) != wire.CONTROL:
                continue
            m = wire.decode_control(msg.data)
            if m["kind"] == "blob":
                r = await http.get(f"{server.base_url}/api/room/blob/{m['blob']}", ssl=pin,
                                   headers=auth(room["doctor_token"]))
                data = await r.read()
                if hashlib.sha256(data).hexdigest() == m["sha256"]:  # else a newer one came
                    blobs.append((m["blob"], data))

    watcher = asyncio.create_task(watch())
    out, _ = await proc.communicate()
    await asyncio.sleep(0.5)  # the last blob's fetch
    watcher.cancel()
    await ws.close()
    return proc.returncode, out.decode(), blobs


def test_patient_sends_texture_updates_as_the_texture_improves(tls, sample):  # noqa: F811
    @serve(tls)
    async def body(server, http, pin):
        rc, out, blobs = await patient_run(server, http, pin, sample, duration=14)
        assert rc == 0, out
        textures = [data for name, data in blobs if name == "texture"]
        assert len(textures) >= 2, (out, [(n, len(d)) for n, d in blobs])
        # Fused only once the shape is fitted: after the second model (the fitted shape).
        assert [n for n, _ in blobs][:2] == ["model", "model"]
        size = FusionOptions().size
        seen = []
        for data in textures:
            assert data[8:12] == b"WEBP" and len(data) <= MAX_TEXTURE_BYTES
            img = formats.decode(data)
            assert img.shape == (size, size, 4)  # BGR + confidence in alpha
            seen.append((img[..., 3] > 0).mean())
        assert seen[-1] > seen[0] > 0, seen


def test_no_texture_sends_none(tls, sample):  # noqa: F811
    @serve(tls)
    async def body(server, http, pin):
        rc, out, blobs = await patient_run(server, http, pin, sample, "--no-texture", duration=9)
        assert rc == 0, out
        # The fitted shape's model came, and no texture in the seconds after it.
        assert [n for n, _ in blobs] == ["model", "model"], out
