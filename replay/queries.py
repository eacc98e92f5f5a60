"""Read-only queries over the buffer's tables for the service layer: what is new since a sequence number, and
the drive logs as records. The service never names a table; it asks here and gets plain values back.

Each function opens its own short session from the caller's factory, so callers that hold no ``ReplayBuffer``
(the API's log listing, the continual-learning policy) still read through the package that owns the schema.
"""

from __future__ import annotations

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


def recent_logs(factory: sessionmaker[Session], limit: int = 100, offset: int = 0) -> list[LogRecord]:
    """Logs, newest registration first, one page of them."""
    with factory() as session:
        rows = session.scalars(select(LogRow).order_by(LogRow.id.desc()).limit(limit).offset(offset)).all()
        return [LogRecord.model_validate(row) for row in rows]


def count_logs(factory: sessionmaker[Session]) -> int:
    with factory() as session:
        return int(session.scalar(select(func.count()).select_from(LogRow)) or 0)
