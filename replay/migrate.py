"""Alembic migrations shipped inside the package, run programmatically (no alembic.ini at runtime).

``upgrade`` is called whenever a buffer opens and by ``pwm db upgrade``. Two processes starting at once are
serialised: a PostgreSQL advisory lock, or an ``flock`` beside the SQLite file; the second one then finds the
schema current and does nothing.
"""

from __future__ import annotations

import logging
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Connection, Engine
from sqlalchemy.exc import SQLAlchemyError

from replay.db import make_engine, redact_url
from replay.errors import MigrationError
from replay.locking import MIGRATION_LOCK_KEY, advisory_lock, begin_write, file_lock

log = logging.getLogger(__name__)

MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"


def alembic_config() -> Config:
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    return config


def head_revision() -> str:
    """The newest revision this code ships."""
    head = ScriptDirectory.from_config(alembic_config()).get_current_head()
    if head is None:
        raise MigrationError(f"no migrations found in {MIGRATIONS_DIR}")
    return head


def current_revision(conn: Connection) -> str | None:
    """The revision the database is at (None for an empty database)."""
    return MigrationContext.configure(conn).get_current_revision()


def _upgrade_locked(conn: Connection, head: str) -> bool:
    # One transaction for the whole upgrade (SQLite and PostgreSQL both have transactional DDL), so a crash
    # mid-migration leaves the old schema, not half a new one. Alembic joins a transaction already open.
    begin_write(conn)
    if current_revision(conn) == head:
        conn.rollback()
        return False
    config = alembic_config()
    config.attributes["connection"] = conn
    command.upgrade(config, "head")
    conn.commit()
    return True


def upgrade(url: str | Engine) -> str:
    """Bring the database at ``url`` (or behind an engine) to the head revision; returns that revision."""
    engine = make_engine(url) if isinstance(url, str) else url
    head = head_revision()
    try:
        with engine.connect() as conn:
            if current_revision(conn) == head:  # the common case: nothing to do, no lock needed
                return head
            conn.rollback()
            if conn.dialect.name == "sqlite":
                database = engine.url.database
                lock_path = Path(f"{database}.migrate.lock") if database and database != ":memory:" else None
                if lock_path is None:
                    changed = _upgrade_locked(conn, head)
                else:
                    with file_lock(lock_path):
                        changed = _upgrade_locked(conn, head)
            else:
                with advisory_lock(conn, MIGRATION_LOCK_KEY):
                    changed = _upgrade_locked(conn, head)
    except SQLAlchemyError as exc:
        raise MigrationError(f"migrating {redact_url(str(engine.url))} failed: {exc}") from exc
    finally:
        if isinstance(url, str):
            engine.dispose()
    if changed:
        log.info("database %s migrated to %s", redact_url(str(engine.url)), head)
    return head
