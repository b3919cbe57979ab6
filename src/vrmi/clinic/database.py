"""The clinic's database: an engine, its migrations, and sessions.

SQLite in the server's data folder is the embedded default; a PostgreSQL URL runs the same
schema for a clinic. Alembic's migrations (`migrations/`) make and upgrade the schema; the
server upgrades at start, so a newer vrmi opens an older clinic's database.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import sqlalchemy as sa
from alembic import command
from alembic.config import Config
from sqlalchemy.orm import Session, sessionmaker

from vrmi.errors import VrmiError

MIGRATIONS = Path(__file__).with_name("migrations")


def default_url(data_dir: str | os.PathLike) -> str:
    return f"sqlite:///{Path(data_dir).resolve() / 'clinic.db'}"


def _sqlite_pragmas(dbapi_connection, _record) -> None:
    # WAL: readers do not wait for the writer; foreign keys are off in SQLite unless asked.
    cur = dbapi_connection.cursor()
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.execute("PRAGMA busy_timeout=10000")
    cur.execute("PRAGMA synchronous=FULL")  # acknowledged is on disk, even after a power cut
    cur.close()


class Database:
    """One clinic database. `url`: sqlite:///PATH or postgresql://... (psycopg 3)."""

    def __init__(self, url: str) -> None:
        if url.startswith("postgresql://"):
            url = "postgresql+psycopg://" + url.removeprefix("postgresql://")
        self.url = url
        self.sqlite = url.startswith("sqlite")
        try:
            self.engine = sa.create_engine(url, pool_pre_ping=True)
        except (sa.exc.ArgumentError, ImportError) as e:
            raise VrmiError(f"--database {safe_url(url)}: {e}") from None
        if self.sqlite:
            sa.event.listen(self.engine, "connect", _sqlite_pragmas)
        self._sessions = sessionmaker(self.engine, expire_on_commit=False)

    def migrate(self) -> None:
        """Create or upgrade the schema to this vrmi's newest migration."""
        cfg = Config()
        cfg.set_main_option("script_location", str(MIGRATIONS))
        try:
            with self.engine.begin() as conn:
                cfg.attributes["connection"] = conn
                command.upgrade(cfg, "head")
        except sa.exc.OperationalError as e:
            raise VrmiError(f"database {safe_url(self.url)} cannot be reached: "
                            f"{str(e.orig).strip().splitlines()[0]}") from None

    @contextmanager
    def session(self) -> Iterator[Session]:
        """A transaction: committed when the block ends, rolled back if it raises."""
        with self._sessions() as s, s.begin():
            if self.sqlite:
                # sqlite3 opens a transaction only at the first write, after the reads before
                # it: two threads appending to the audit chain would read the same head. The
                # write lock first, so sessions do not interleave (raw connections unchanged).
                raw = s.connection().connection.dbapi_connection
                if raw is not None and not raw.in_transaction:
                    raw.execute("BEGIN IMMEDIATE")
            yield s

    def dispose(self) -> None:
        self.engine.dispose()


def safe_url(url: str) -> str:
    """The URL without its password, for messages and logs."""
    return sa.engine.make_url(url).render_as_string(hide_password=True)
