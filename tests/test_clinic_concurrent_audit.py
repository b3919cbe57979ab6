"""Audit events appended from several threads at once (the server runs each request's
database work in a thread): every one is kept, the chain stays whole, on SQLite and
PostgreSQL. SQLite's transactions used to open at their first write, after reading the
chain's head, so two threads read the same head and one failed on its sequence number."""

from __future__ import annotations

import threading

import sqlalchemy as sa

from vrmi.clinic import audit, schema


def test_threads_appending_at_once_keep_the_chain_whole(database):
    errors: list[BaseException] = []
    start = threading.Barrier(4)

    def append(k: int) -> None:
        start.wait()
        try:
            for i in range(25):
                with database.session() as s:
                    s.scalar(sa.select(sa.func.count()).select_from(schema.AuditEvent))  # a read first
                    audit.record(s, "system", "concurrency_check", detail={"thread": k, "i": i})
        except BaseException as e:  # noqa: BLE001 (reported below, with the others)
            errors.append(e)

    threads = [threading.Thread(target=append, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert errors == []
    with database.session() as s:
        n = s.scalar(sa.select(sa.func.count()).select_from(schema.AuditEvent)
                     .where(schema.AuditEvent.action == "concurrency_check"))
        assert n == 100 and audit.verify(s).broken_at is None
