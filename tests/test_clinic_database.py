"""The clinic's schema comes from its migrations, the same on SQLite and PostgreSQL."""

from __future__ import annotations

import sqlalchemy as sa

from vrmi.clinic.database import Database, safe_url
from vrmi.clinic.schema import Base, Clinician


def test_migrations_make_every_table_and_run_twice(database):
    tables = set(sa.inspect(database.engine).get_table_names())
    assert set(Base.metadata.tables) <= tables
    assert "alembic_version" in tables
    database.migrate()  # an up-to-date database is left as it is
    with database.session() as s:
        s.add(Clinician(username="ada", display_name="Ada", password_hash="x"))
    with database.session() as s:
        assert s.scalars(sa.select(Clinician.username)).all() == ["ada"]


def test_a_database_that_cannot_be_reached_is_one_clear_error(tmp_path):
    import pytest

    from vrmi.errors import VrmiError

    db = Database(f"postgresql://vrmi:secret@/nothing?host={tmp_path}")
    with pytest.raises(VrmiError, match="cannot be reached") as e:
        db.migrate()
    assert "secret" not in str(e.value)
    assert "***" in safe_url("postgresql://vrmi:secret@localhost/x")
