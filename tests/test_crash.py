"""kill -9 of the real commands at seeded moments, a few kills: what bench/crash.py measures over
many runs, kept as a property. Each kill is os.kill(pid, SIGKILL) of the command's own process."""

from __future__ import annotations

import asyncio
import random
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import crash  # noqa: E402
import live  # noqa: E402
from test_streaming_server import pose_session  # noqa: E402

SEED = 18


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = live.Server("127.0.0.1", tmp_path_factory.mktemp("relay"))
    yield s
    s.close()


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    path = tmp_path_factory.mktemp("session") / "s.mcap"
    pose_session(path)
    return path


def test_process_killed_while_writing_leaves_the_session_whole_or_absent(sample, tmp_path):
    # While it writes: that is where a torn file could be left (earlier, nothing is on disk).
    r = crash.crash_process(sample / "video.mp4", tmp_path, 1, random.Random(SEED), writing_only=True,
                            options=("--no-refine",))
    assert r["kills"] == 1, r["runs"]
    assert r["unreadable_sessions"] == 0, r["runs"]


def test_upload_killed_midway_resumes_when_run_again(server, session):
    r = asyncio.run(crash.crash_upload(server, session, 1, random.Random(SEED)))
    assert r["kills"] == 1, r["runs"]
    assert r["uploads_not_resumed"] == 0, r["runs"]


def test_patient_killed_the_relay_serves_on_and_takes_it_back(server, sample):
    r = asyncio.run(crash.crash_patient(server, sample / "video.mp4", 1, random.Random(SEED)))
    assert r["kills"] == 1, r["runs"]
    assert r["relay_down"] == 0 and r["not_accepted_again"] == 0 and r["offline_not_told"] == 0, r["runs"]
    assert r["orphans"] == 0, r["runs"]


def test_serve_killed_restarts_with_its_certificate(session, tmp_path):
    # The clinic's server killed mid-upload (chunks on its disk), then once an upload was
    # acknowledged: after each restart everything acknowledged is there and the upload resumed.
    r = asyncio.run(crash.crash_serve(session, tmp_path, 1, random.Random(SEED), mid_upload=True))
    assert r["kills"] == 1 and r["restarted"] == 1, r["runs"]
    assert r["certificate_survives"], r["runs"]  # the invitations' pin still holds
    (run,) = r["runs"]
    assert run["phase"] == "uploading" and sum(run["chunks_kept"]) > 0, run
    assert r["missing_after_restart"] == 0 and r["uploads_not_resumed"] == 0, r["runs"]
    assert r["upload_unclean_exits"] == 0 and r["kept_all"], r["runs"]
    r = asyncio.run(crash.crash_serve(session, tmp_path, 1, random.Random(SEED), after_delivery=True))
    (run,) = r["runs"]
    assert run["phase"] == "delivered" and run["acknowledged"], run
    assert r["missing_after_restart"] == 0 and r["kept_all"], r["runs"]
