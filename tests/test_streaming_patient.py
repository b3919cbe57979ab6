"""vrmi patient / upload: bad input fails fast, tracking errors exit non-zero, and the
invitation can stay off the command line."""

from __future__ import annotations

import argparse
import asyncio
import io

import cv2
import numpy as np
import pytest

from vrmi.cli import patient, upload
from vrmi.errors import VrmiError


def args_for(source, **kw):
    base = dict(command="patient", source=str(source), join="https://127.0.0.1:1/join#token=x",
                server=None, cafile=None, transport="wss", hand_length_mm=None, side=None,
                intrinsics=None, mano=None, mirrored=False, texture=None, no_texture=False,
                loop=False, duration=None)
    base.update(kw)
    return argparse.Namespace(**base)


class FakePublisher:
    def __init__(self):
        self.stats = {"poses_sent": 0, "poses_replaced": 0, "connections": 1}
        self._stopped = asyncio.Event()

    def clock_us(self):
        return 0

    def stop(self):
        self._stopped.set()

    def publish_blob(self, name, data):
        return asyncio.get_running_loop().create_future()

    def set_stream(self, stream):
        pass

    def publish_pose(self, pose):
        pass

    async def run(self):
        await self._stopped.wait()


@pytest.fixture
def images(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"{i:03d}.png"), np.full((48, 64, 3), 100, np.uint8))
    return folder


@pytest.fixture
def connects(monkeypatch):
    calls = []

    async def fake_connect(args):
        calls.append(args)
        return FakePublisher()

    monkeypatch.setattr(patient, "connect", fake_connect)
    return calls


def test_bad_source_or_intrinsics_fail_before_connecting(tmp_path, images, connects):
    with pytest.raises(VrmiError, match="no such file"):
        asyncio.run(patient._main(args_for(tmp_path / "missing.mp4")))
    bad = tmp_path / "K.json"
    bad.write_text("{not json")
    with pytest.raises(VrmiError, match="not JSON"):
        asyncio.run(patient._main(args_for(images, intrinsics=str(bad))))
    assert connects == []
    from vrmi.cli import main

    assert main(["patient", "--source", str(tmp_path / "missing.mp4"), "--join", "ABCD-EFGH"]) == 2
    assert connects == []


def test_a_tracking_failure_is_an_error_not_exit_0(images, connects, monkeypatch):
    import vrmi.pipeline.live as live

    class Failing:
        def __init__(self, *a, **kw):
            raise RuntimeError("fit_shape did not converge\n  (details)")

    monkeypatch.setattr(live, "LiveTracker", Failing)
    with pytest.raises(VrmiError) as e:
        asyncio.run(asyncio.wait_for(patient._main(args_for(images)), 20))
    assert str(e.value) == "tracking failed: RuntimeError: fit_shape did not converge"
    assert len(connects) == 1


def test_the_invitation_from_stdin_or_the_environment(monkeypatch):
    link = "https://h:1/join#token=secret&fp=00"
    ns = argparse.Namespace
    assert patient.invitation(ns(join="-"), stdin=io.StringIO(link + "\n")) == link
    assert patient.invitation(ns(join=None), environ={patient.INVITATION_ENV: link}) == link
    assert patient.invitation(ns(join="ABCD-EFGH"), environ={patient.INVITATION_ENV: link}) == "ABCD-EFGH"
    with pytest.raises(VrmiError, match="VRMI_INVITATION"):
        patient.invitation(ns(join=None), environ={})
    with pytest.raises(VrmiError, match="stdin"):
        patient.invitation(ns(join="-"), stdin=io.StringIO(""))
    # Both commands take --join as optional and say so in --help.
    for mod, extra in ((patient, ["--source", "0"]), (upload, ["s.mcap"])):
        p = argparse.ArgumentParser()
        sub = p.add_subparsers(dest="command")
        mod.add_parser(sub)
        name = mod.__name__.rsplit(".", 1)[1]
        assert p.parse_args([name, *extra]).join is None
        assert "VRMI_INVITATION" in sub.choices[name].format_help()
