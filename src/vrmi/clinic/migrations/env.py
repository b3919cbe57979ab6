"""Alembic's environment: run on the connection database.Database.migrate hands over."""

from alembic import context

from vrmi.clinic.schema import Base

connection = context.config.attributes["connection"]
# render_as_batch: SQLite alters a table by copying it; Alembic does that when asked.
context.configure(connection=connection, target_metadata=Base.metadata,
                  render_as_batch=connection.dialect.name == "sqlite")
with context.begin_transaction():
    context.run_migrations()
