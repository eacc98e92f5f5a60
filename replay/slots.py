"""Dense slot bookkeeping: inserting a sample row and removing one, keeping slots, log slots and the priority tree.

Within a split the rows hold slots ``0 .. n-1`` (and within a log ``0 .. m-1``), so a sampler can draw a
uniform integer and find its row through a unique index. Removing a row moves the split's (and the log's) last
row into the hole. Every function runs inside the caller's write transaction, with the writer lock held, and
updates the counters in ``state`` (written back by the caller).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

from sqlalchemy import Connection, Table, delete, insert, select, update

from replay import state as st
from replay import sumtree
from replay.schema import LogRow, SampleRow

_S = cast(Table, SampleRow.__table__)
_L = cast(Table, LogRow.__table__)
_INSERT = insert(_S).returning(_S.c.id)


@dataclass(frozen=True)
class Victim:
    """The columns of a row that removing it needs."""

    id: int
    split: str
    slot: int
    log_id: int
    log_slot: int
    priority: float
    blob_key: str
    x_star_key: str | None
    nbytes: int


VICTIM_COLUMNS = (
    _S.c.id,
    _S.c.split,
    _S.c.slot,
    _S.c.log_id,
    _S.c.log_slot,
    _S.c.priority,
    _S.c.blob_key,
    _S.c.x_star_key,
    (_S.c.blob_bytes + _S.c.x_star_bytes).label("nbytes"),
)


def victim_from_row(row: Any) -> Victim:
    return Victim(
        int(row.id),
        str(row.split),
        int(row.slot),
        int(row.log_id),
        int(row.log_slot),
        float(row.priority),
        str(row.blob_key),
        row.x_star_key,
        int(row.nbytes),
    )


def log_sizes(conn: Connection, log_ids: set[int]) -> dict[int, int]:
    rows = conn.execute(select(_L.c.id, _L.c.samples).where(_L.c.id.in_(sorted(log_ids))))
    return {int(i): int(n) for i, n in rows}


def insert_row(conn: Connection, values: dict[str, Any], state: dict[str, int], log_samples: dict[int, int]) -> int:
    """Insert one sample row at the end of its split and its log; returns its id."""
    split = values["split"]
    log_id = values["log_id"]
    if log_id not in log_samples:
        log_samples.update(log_sizes(conn, {log_id}))
    n = state[st.size_key(split)]
    m = log_samples[log_id]
    row = dict(values, seq=state[st.SEQ], slot=n, log_slot=m)
    # Values as parameters of one cached statement: building .values(**row) per row costs more than the insert.
    sample_id = int(conn.execute(_INSERT, row).scalar_one())
    sumtree.append(conn, split, n, [float(values["priority"])])
    state[st.size_key(split)] = n + 1
    state[st.SEQ] += 1
    state[st.BYTES] += int(values["blob_bytes"]) + int(values.get("x_star_bytes", 0))
    log_samples[log_id] = m + 1
    return sample_id


def remove_row(conn: Connection, victim: Victim, state: dict[str, int], log_samples: dict[int, int]) -> None:
    """Delete one row and fill its slots with the last rows of its split and log."""
    if victim.log_id not in log_samples:
        log_samples.update(log_sizes(conn, {victim.log_id}))
    conn.execute(delete(_S).where(_S.c.id == victim.id))
    n = state[st.size_key(victim.split)]
    last = n - 1
    if victim.slot != last:
        moved = conn.execute(select(_S.c.id, _S.c.priority).where(_S.c.split == victim.split, _S.c.slot == last)).one()
        conn.execute(update(_S).where(_S.c.id == moved.id).values(slot=victim.slot))
        sumtree.add(conn, victim.split, n, {victim.slot: float(moved.priority) - victim.priority})
    sumtree.truncate(conn, victim.split, last)
    m = log_samples[victim.log_id]
    if victim.log_slot != m - 1:
        conn.execute(
            update(_S).where(_S.c.log_id == victim.log_id, _S.c.log_slot == m - 1).values(log_slot=victim.log_slot)
        )
    state[st.size_key(victim.split)] = last
    state[st.BYTES] -= victim.nbytes
    state["evicted"] += 1
    log_samples[victim.log_id] = m - 1


def write_log_sizes(conn: Connection, log_samples: dict[int, int]) -> None:
    for log_id, count in log_samples.items():
        conn.execute(update(_L).where(_L.c.id == log_id).values(samples=count))
