"""Shared fixtures: the hand models, one short synthetic recording per test run, and the
clinic's database on SQLite and on a real PostgreSQL server."""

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


@pytest.fixture(scope="session")
def postgres_cluster():
    from services.postgres import Cluster

    cluster = Cluster()
    yield cluster
    cluster.stop()


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request, tmp_path) -> str:
    """A fresh, empty clinic database: every clinic test runs on both backends."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'clinic.db'}"
    return request.getfixturevalue("postgres_cluster").new_database()


@pytest.fixture
def database(database_url):
    """The clinic's database at database_url, migrated to the newest schema."""
    from vrmi.clinic.database import Database

    db = Database(database_url)
    db.migrate()
    yield db
    db.dispose()
