"""Durable buffer counters (``buffer_state``): split sizes, byte total, insertion sequence and event counters.

The structural keys (sizes, bytes, sequence, reservoir count) change only under the writer lock; the sampling
counters are bumped by samplers with atomic ``value = value + n`` updates, so both kinds survive restarts and
several processes without lost updates.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import cast

from sqlalchemy import Connection, Table, bindparam, select, update
from sqlalchemy.dialects import postgresql, sqlite

from replay.records import SPLITS
from replay.schema import BufferStateRow

_T = cast(Table, BufferStateRow.__table__)

SEQ = "seq"  # next insertion sequence number
BYTES = "bytes"  # blob bytes referenced by rows (samples and pseudo ground truth)
GRID_SIZE = "grid_size"  # the grid size every sample of this buffer has (0 until the first sample)
RESERVOIR_SEEN = "reservoir_seen"  # unique samples ever offered to the buffer (reservoir sampling's n)
X_STAR_CORRUPT = "x_star_corrupt"  # pseudo ground truths dropped (stale again) because their blob was corrupt
RELEASED = "released"  # quarantined samples released after their blob verified again (replay.quarantine)
COUNTERS = (
    "inserted",
    "duplicates",
    "evicted",
    "dropped",
    "sampled",
    "sample_calls",
    "priority_updates",
    X_STAR_CORRUPT,
    RELEASED,
)


def size_key(split: str) -> str:
    return f"n:{split}"


ALL_KEYS = (SEQ, BYTES, GRID_SIZE, RESERVOIR_SEEN, *COUNTERS, *(size_key(s) for s in SPLITS))


def ensure_keys(conn: Connection) -> None:
    """Create every counter at zero if missing (safe to run from several processes at once)."""
    rows = [{"key": key, "value": 0} for key in ALL_KEYS]
    if conn.dialect.name == "postgresql":
        conn.execute(postgresql.insert(_T).values(rows).on_conflict_do_nothing())
    else:
        conn.execute(sqlite.insert(_T).values(rows).on_conflict_do_nothing())


def load(conn: Connection) -> dict[str, int]:
    values = dict.fromkeys(ALL_KEYS, 0)
    values.update({str(k): int(v) for k, v in conn.execute(select(_T.c.key, _T.c.value))})
    return values


def write(conn: Connection, values: Mapping[str, int], keys: Iterable[str]) -> None:
    """Set ``keys`` to their values (writer lock held: nobody else changes these keys)."""
    params = [{"b_key": k, "b_value": int(values[k])} for k in keys]
    if params:
        stmt = update(_T).where(_T.c.key == bindparam("b_key")).values(value=bindparam("b_value"))
        conn.execute(stmt, params)


def bump(conn: Connection, deltas: Mapping[str, int]) -> None:
    """Add ``deltas`` atomically (no lock needed)."""
    params = [{"b_key": k, "b_delta": int(d)} for k, d in deltas.items() if d]
    if params:
        stmt = update(_T).where(_T.c.key == bindparam("b_key")).values(value=_T.c.value + bindparam("b_delta"))
        conn.execute(stmt, params)
