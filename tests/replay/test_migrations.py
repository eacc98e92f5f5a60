"""Alembic migrations: applied on open, idempotent, safe from two processes at once, and mirroring schema.py."""

from __future__ import annotations

import multiprocessing as mp
from pathlib import Path

from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect

from replay.db import make_engine
from replay.migrate import current_revision, head_revision, upgrade
from replay.schema import Base


def _upgrade(url: str) -> None:
    upgrade(url)


def test_upgrade_creates_the_schema_of_the_models(db_url: str) -> None:
    assert upgrade(db_url) == head_revision()
    engine = make_engine(db_url)
    try:
        with engine.connect() as conn:
            assert current_revision(conn) == head_revision()
            tables = set(inspect(conn).get_table_names())
            assert {"logs", "samples", "buffer_state", "priority_tree", "models", "jobs"} <= tables
            diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
            assert diff == [], diff  # the migrations create exactly what schema.py declares
    finally:
        engine.dispose()
    assert upgrade(db_url) == head_revision()  # a second run is a no-op


def test_two_processes_migrating_at_once(db_url: str, data_dir: Path) -> None:
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_upgrade, args=(db_url,)) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    engine = make_engine(db_url)
    try:
        with engine.connect() as conn:
            assert current_revision(conn) == head_revision()
    finally:
        engine.dispose()
