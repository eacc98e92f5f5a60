"""The storage every buffer component shares: the engine, the blob store and the writer lock, with the three
kinds of transaction they run in (writer-locked, write, read snapshot) and the blob deletion that follows a
commit which dropped rows.

An insert writes its blobs (durable and whole: fsynced and renamed, or PUT to a bucket) before the row that names
them commits, all under the writer lock, so a crash at any moment leaves at most orphan blobs (swept by
``vacuum``), never a row without its blob.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

from sqlalchemy import Connection, Engine, Table, select

from replay.blobs import BlobStore
from replay.locking import begin_snapshot, begin_write, writer_lock
from replay.schema import SampleRow

_S = cast(Table, SampleRow.__table__)
CHUNK = 500  # ids per IN (...) list, below every driver's parameter limit


def chunks(values: Sequence[Any]) -> Iterator[Sequence[Any]]:
    """``values`` in slices of at most ``CHUNK``, for IN lists."""
    for start in range(0, len(values), CHUNK):
        yield values[start : start + CHUNK]


@dataclass(frozen=True)
class Store:
    """Rows in the database behind ``engine``, arrays in ``blobs`` (a folder or a bucket); ``lock_file`` (a local
    file) serialises SQLite writers."""

    engine: Engine
    blobs: BlobStore
    lock_file: Path

    @contextmanager
    def writer(self) -> Iterator[Connection]:
        """A connection holding the writer lock (see ``replay.locking``)."""
        with self.engine.connect() as conn, writer_lock(conn, self.lock_file):
            yield conn

    @contextmanager
    def write_txn(self, conn: Connection) -> Iterator[Connection]:
        """One write transaction on ``conn``: committed on success, rolled back on any error."""
        if conn.in_transaction():
            conn.rollback()
        begin_write(conn)
        try:
            yield conn
            conn.commit()
        except BaseException:
            conn.rollback()
            raise

    @contextmanager
    def snapshot(self) -> Iterator[Connection]:
        """A read-only connection that sees one consistent state of the database."""
        with self.engine.connect() as conn:
            begin_snapshot(conn)
            try:
                yield conn
            finally:
                conn.rollback()

    def delete_unreferenced(self, conn: Connection, keys: Iterable[str]) -> None:
        """Delete blobs no row names any more (writer lock held, after the commit that dropped them)."""
        wanted = sorted(set(keys))
        if not wanted:
            return
        still: set[str] = set()
        for chunk in chunks(wanted):
            still.update(conn.execute(select(_S.c.blob_key).where(_S.c.blob_key.in_(chunk))).scalars())
            still.update(conn.execute(select(_S.c.x_star_key).where(_S.c.x_star_key.in_(chunk))).scalars())
        conn.rollback()
        self.blobs.delete_many([key for key in wanted if key not in still])
