"""How buffer processes stay out of each other's way: one writer at a time, and consistent reads.

Writers (inserts, evictions, priority updates, blob deletions) hold a writer lock for the whole of their work,
commit included, and delete blob files only while still holding it, after the commit that dropped the rows. So
an inserter that checks its blobs under the lock before committing can never end up with a row whose blob a
concurrent eviction removed. PostgreSQL: a session advisory lock (released by the server if the process dies).
SQLite: an ``flock`` on a file in the blob folder (released by the kernel if the process dies) plus
``BEGIN IMMEDIATE`` for each write transaction, so two writers never deadlock on a lock upgrade.

Readers take a snapshot (``BEGIN`` on SQLite's WAL, ``REPEATABLE READ`` on PostgreSQL) so a sampler sees one
consistent slot layout and priority tree across its few statements.
"""

from __future__ import annotations

import fcntl
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from sqlalchemy import Connection, text

# Arbitrary but fixed advisory-lock keys ("pwm" + purpose), shared by every pwm process on a database.
WRITER_LOCK_KEY = 0x70776D_0001
MIGRATION_LOCK_KEY = 0x70776D_0002


def is_sqlite(conn: Connection) -> bool:
    return conn.dialect.name == "sqlite"


@contextmanager
def file_lock(path: Path) -> Iterator[None]:
    """An exclusive ``flock`` on ``path`` (created if needed), held for the block."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


@contextmanager
def advisory_lock(conn: Connection, key: int) -> Iterator[None]:
    """A PostgreSQL session advisory lock on ``conn``, held across the transactions run inside the block."""
    conn.execute(text("SELECT pg_advisory_lock(:k)"), {"k": key})
    conn.commit()
    try:
        yield
    finally:
        if conn.in_transaction():
            conn.rollback()
        conn.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": key})
        conn.commit()


@contextmanager
def writer_lock(conn: Connection, lock_file: Path) -> Iterator[None]:
    """The buffer's writer lock (see the module docstring)."""
    if is_sqlite(conn):
        with file_lock(lock_file):
            yield
    else:
        with advisory_lock(conn, WRITER_LOCK_KEY):
            yield


def begin_write(conn: Connection) -> None:
    """Start a write transaction on ``conn`` (call first thing after a commit or on a fresh connection)."""
    if is_sqlite(conn):
        # Take SQLite's write lock now rather than on the first write, so the busy timeout applies.
        conn.exec_driver_sql("BEGIN IMMEDIATE")


def begin_snapshot(conn: Connection) -> None:
    """Start a read-only transaction that sees one consistent state for all its statements."""
    if is_sqlite(conn):
        conn.exec_driver_sql("BEGIN")
    else:
        conn.execute(text("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ, READ ONLY"))
