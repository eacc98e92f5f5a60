"""Engines and sessions for SQLite (embedded, WAL) and PostgreSQL, with errors that never leak a password."""

from __future__ import annotations

import dataclasses
import datetime as dt
import logging
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

from replay.errors import DatabaseUnavailableError

log = logging.getLogger(__name__)

T = TypeVar("T")


def redact_url(url: str) -> str:
    """The URL with its password replaced by ***, for messages and logs."""
    try:
        return make_url(url).render_as_string(hide_password=True)
    except ArgumentError:
        return "<unparseable database URL>"


def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
    cur = dbapi_conn.cursor()
    # WAL lets readers (the API) run beside one writer (the worker); NORMAL stays consistent on crash and
    # loses at most the last commits on power loss (see ANCHORS.md). busy_timeout waits instead of failing.
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA synchronous=NORMAL")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.execute("PRAGMA busy_timeout=30000")
    cur.execute("PRAGMA temp_store=MEMORY")
    cur.close()


def make_engine(url: str, **kwargs: Any) -> Engine:
    """Create an engine and check that the database answers; raise ``DatabaseUnavailableError`` if not."""
    try:
        parsed = make_url(url)
    except ArgumentError as exc:
        raise DatabaseUnavailableError(f"invalid database URL {redact_url(url)}") from exc
    if parsed.get_backend_name() == "sqlite":
        if parsed.database and parsed.database != ":memory:":
            try:
                Path(parsed.database).parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise DatabaseUnavailableError(
                    f"database {redact_url(url)} is unreachable: cannot create its folder ({exc.strerror or exc})"
                ) from exc
        engine = create_engine(url, connect_args={"timeout": 30}, **kwargs)
        event.listen(engine, "connect", _sqlite_pragmas)
    else:
        engine = create_engine(url, pool_pre_ping=True, **kwargs)
    try:
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
    except (OperationalError, ModuleNotFoundError) as exc:
        engine.dispose()
        reason = str(getattr(exc, "orig", exc)).strip().splitlines()[0] if str(exc) else type(exc).__name__
        raise DatabaseUnavailableError(f"database {redact_url(url)} is unreachable: {reason}") from exc
    return engine


def session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)


@contextmanager
def transaction(factory: sessionmaker[Session]) -> Iterator[Session]:
    """A session that commits on success and rolls back on any error."""
    with factory() as session, session.begin():
        yield session


def as_utc(value: dt.datetime | None) -> dt.datetime | None:
    """A timestamp read back from the database, zone-aware. SQLite returns naive values; pwm writes UTC only."""
    if value is None or value.tzinfo is not None:
        return value
    return value.replace(tzinfo=dt.UTC)


def snapshot(cls: type[T], row: object) -> T:
    """The dataclass ``cls`` filled from the ORM row's attributes of the same names, detached from the session:
    timestamps zone-aware (``as_utc``), JSON columns copied, and NULL read as the field's default where it has one
    (a row written before a column existed)."""
    values: dict[str, Any] = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        value = getattr(row, f.name)
        if isinstance(value, dt.datetime):
            value = as_utc(value)
        elif isinstance(value, dict):
            value = dict(value)
        elif value is None and f.default_factory is not dataclasses.MISSING:
            value = f.default_factory()
        elif value is None and f.default is not dataclasses.MISSING:
            value = f.default
        values[f.name] = value
    return cls(**values)
