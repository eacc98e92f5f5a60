"""Read-only queries over the buffer's tables for the service layer: what is new since a sequence number, and
the drive logs as records. The service never names a table; it asks here and gets plain values back.

Each function opens its own short session from the caller's factory, so callers that hold no ``ReplayBuffer``
(the API's log listing, the continual-learning policy) still read through the package that owns the schema.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from replay.records import LogRecord
from replay.schema import LogRow, SampleRow

# Insertion sequence numbers start at 0, so "nothing seen yet" is one below.
BEFORE_FIRST_SEQ = -1


def newest_seq(factory: sessionmaker[Session], split: str = "train") -> int:
    """The insertion sequence number of the newest sample of ``split`` (``BEFORE_FIRST_SEQ`` when empty)."""
    with factory() as session:
        value = session.scalar(select(func.max(SampleRow.seq)).where(SampleRow.split == split))
    return int(value) if value is not None else BEFORE_FIRST_SEQ


def count_new(
    factory: sessionmaker[Session], since_seq: int, until_seq: int | None = None, split: str = "train"
) -> int:
    """Samples of ``split`` inserted after ``since_seq`` (and up to ``until_seq``): one indexed range count."""
    query = select(func.count()).select_from(SampleRow).where(SampleRow.split == split, SampleRow.seq > since_seq)
    if until_seq is not None:
        query = query.where(SampleRow.seq <= until_seq)
    with factory() as session:
        return int(session.scalar(query) or 0)


def new_sample_ids(factory: sessionmaker[Session], since_seq: int, until_seq: int, split: str = "train") -> list[int]:
    """Ids of the samples of ``split`` inserted in ``(since_seq, until_seq]``, oldest first."""
    query = (
        select(SampleRow.id)
        .where(SampleRow.split == split, SampleRow.seq > since_seq, SampleRow.seq <= until_seq)
        .order_by(SampleRow.seq)
    )
    with factory() as session:
        return [int(i) for i in session.scalars(query)]


def count_samples(factory: sessionmaker[Session], split: str) -> int:
    """How many samples the buffer holds in ``split``."""
    with factory() as session:
        return int(session.scalar(select(func.count()).select_from(SampleRow).where(SampleRow.split == split)) or 0)


def log_id_for(factory: sessionmaker[Session], sha256: str) -> int | None:
    """The id of the log registered with these bytes, or None when they are new."""
    with factory() as session:
        return session.scalars(select(LogRow.id).where(LogRow.sha256 == sha256)).first()


def log_record(factory: sessionmaker[Session], log_id: int) -> LogRecord | None:
    """The log with this id, or None."""
    with factory() as session:
        row = session.get(LogRow, log_id)
        return LogRecord.model_validate(row) if row is not None else None


# The columns a log listing may be ordered by (the API's ``sort`` values); ties fall back to the id.
LOG_SORT_KEYS: dict[str, Any] = {
    "id": LogRow.id,
    "name": LogRow.original_name,
    "samples": LogRow.samples,
    "size": LogRow.size_bytes,
    "created": LogRow.created_at,
    "status": LogRow.status,
    "split": LogRow.split,
}


def recent_logs(
    factory: sessionmaker[Session],
    limit: int = 100,
    offset: int = 0,
    sort: str = "id",
    descending: bool = True,
    status: str | None = None,
) -> list[LogRecord]:
    """One page of logs ordered by ``sort`` (a ``LOG_SORT_KEYS`` name; newest registration first by default),
    optionally only those with ``status``."""
    column = LOG_SORT_KEYS[sort]
    order = (column.desc(), LogRow.id.desc()) if descending else (column.asc(), LogRow.id.asc())
    query = select(LogRow).order_by(*order).limit(limit).offset(offset)
    if status is not None:
        query = query.where(LogRow.status == status)
    with factory() as session:
        return [LogRecord.model_validate(row) for row in session.scalars(query).all()]


def count_logs(factory: sessionmaker[Session], status: str | None = None) -> int:
    query = select(func.count()).select_from(LogRow)
    if status is not None:
        query = query.where(LogRow.status == status)
    with factory() as session:
        return int(session.scalar(query) or 0)


@dataclass(frozen=True)
class StoredState:
    """One stored sample as a browsable state: where it came from and how much of it was seen."""

    id: int
    log_id: int
    log_name: str
    split: str
    frame_index: int
    observed_past: float
    observed_full: float
    has_x_star: bool


_STATE_COLUMNS = (
    SampleRow.id,
    SampleRow.log_id,
    LogRow.original_name,
    SampleRow.split,
    SampleRow.frame_index,
    SampleRow.observed_past,
    SampleRow.observed_full,
    SampleRow.x_star_key,
)


def _state(row: Any) -> StoredState:
    return StoredState(
        id=int(row[0]),
        log_id=int(row[1]),
        log_name=str(row[2]),
        split=str(row[3]),
        frame_index=int(row[4]),
        observed_past=float(row[5]),
        observed_full=float(row[6]),
        has_x_star=row[7] is not None,
    )


def stored_states(factory: sessionmaker[Session], split: str, limit: int = 100, offset: int = 0) -> list[StoredState]:
    """One page of the samples of ``split`` in insertion order (the validation states, for ``split='val'``)."""
    query = (
        select(*_STATE_COLUMNS)
        .join(LogRow, LogRow.id == SampleRow.log_id)
        .where(SampleRow.split == split)
        .order_by(SampleRow.seq)
        .limit(limit)
        .offset(offset)
    )
    with factory() as session:
        return [_state(row) for row in session.execute(query)]


def stored_state(factory: sessionmaker[Session], sample_id: int) -> StoredState | None:
    """The sample with this id as a browsable state, or None."""
    query = select(*_STATE_COLUMNS).join(LogRow, LogRow.id == SampleRow.log_id).where(SampleRow.id == sample_id)
    with factory() as session:
        row = session.execute(query).first()
    return _state(row) if row is not None else None


@dataclass(frozen=True)
class TimelinePoint:
    """The buffer as it had grown by ``at``: logs registered and samples they hold now, cumulative."""

    at: dt.datetime
    logs: int
    samples: int


def samples_timeline(factory: sessionmaker[Session], points: int = 100) -> list[TimelinePoint]:
    """Cumulative logs and samples by log registration time, thinned to at most ``points`` points (the last
    one always kept). One narrow scan of ``logs``: thousands of logs are a few milliseconds."""
    query = select(LogRow.created_at, LogRow.samples).order_by(LogRow.created_at, LogRow.id)
    with factory() as session:
        rows = session.execute(query).all()
    if not rows:
        return []
    stride = max(1, -(-len(rows) // max(1, points)))
    timeline: list[TimelinePoint] = []
    samples = 0
    for index, (at, count) in enumerate(rows):
        samples += int(count or 0)
        if (index + 1) % stride == 0 or index == len(rows) - 1:
            when = at.replace(tzinfo=dt.UTC) if at.tzinfo is None else at  # SQLite hands back naive UTC
            timeline.append(TimelinePoint(at=when, logs=index + 1, samples=samples))
    return timeline
