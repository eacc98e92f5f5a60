"""replay.db.snapshot: an ORM row read into a detached dataclass (Job and ModelVersion are made this way)."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from replay.db import make_engine, session_factory, snapshot, transaction
from replay.migrate import upgrade
from replay.schema import JobRow


@dataclass(frozen=True)
class _JobView:
    id: int
    kind: str
    payload: dict[str, Any] = field(default_factory=dict)
    attempts: int = 0
    created_at: dt.datetime | None = None
    lease_until: dt.datetime | None = None


def test_snapshot_of_a_real_row_is_zone_aware_detached_and_defaults_nulls(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'db.sqlite'}")
    upgrade(engine)
    factory = session_factory(engine)
    with transaction(factory) as session:
        row = JobRow(kind="ingest", status="queued", payload={"log_id": 7})
        session.add(row)
        session.flush()
        row_id = row.id
    with factory() as session:
        stored = session.get(JobRow, row_id)
        assert stored is not None
        row = stored
        row.attempts = None  # type: ignore[assignment]  # as a row written before the column had a default reads back
        view = snapshot(_JobView, row)
        assert view.payload is not row.payload
    engine.dispose()
    assert view.id == row_id and view.kind == "ingest"
    assert view.payload == {"log_id": 7}
    assert view.attempts == 0
    assert view.lease_until is None
    assert view.created_at is not None and view.created_at.tzinfo is dt.UTC
