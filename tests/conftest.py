"""Shared fixtures: the hand models and one short synthetic recording per test run."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("GLOG_minloglevel", "2")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

SHARED_TESTDATA = Path(__file__).resolve().parents[1].parent / "shared" / "testdata"


@pytest.fixture(scope="session")
def right_hand():
    from vrmi.hand import load_hand_model

    return load_hand_model("right")


@pytest.fixture(scope="session")
def left_hand():
    from vrmi.hand import load_hand_model

    return load_hand_model("left")


@pytest.fixture(scope="session")
def sample(tmp_path_factory) -> Path:
    """A 2-second rendered sample with ground truth (palm, then back)."""
    from vrmi.synth import synthesize

    return synthesize(tmp_path_factory.mktemp("sample") / "sample", seconds=2.0, fps=30.0)


def shared_testdata(*parts: str) -> Path:
    path = SHARED_TESTDATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"third-party test data absent: {path}")
    return path
