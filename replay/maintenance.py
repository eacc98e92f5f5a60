"""``check`` (every row's blobs exist and hash right; counters and slots add up) and ``vacuum`` (orphan sweep,
exact priority-tree rebuild, database VACUUM)."""

from __future__ import annotations

import time
from dataclasses import asdict
from typing import cast

import numpy as np
from sqlalchemy import Connection, Engine, Table, func, select, text

from replay import state as st
from replay import sumtree
from replay.blobs import BlobStore, SweepReport
from replay.records import SPLITS, CheckReport, VacuumReport
from replay.schema import LogRow, SampleRow

_S = cast(Table, SampleRow.__table__)
_L = cast(Table, LogRow.__table__)


def _consistency(conn: Connection) -> list[str]:
    """Counters and dense slots against what the rows say (aggregates, no row loop)."""
    problems = []
    counters = st.load(conn)
    total_bytes = 0
    for split in SPLITS:
        count, max_slot, min_slot, nbytes = conn.execute(
            select(
                func.count(),
                func.max(_S.c.slot),
                func.min(_S.c.slot),
                func.coalesce(func.sum(_S.c.blob_bytes + _S.c.x_star_bytes), 0),
            ).where(_S.c.split == split)
        ).one()
        total_bytes += int(nbytes)
        expected = counters[st.size_key(split)]
        if int(count) != expected:
            problems.append(f"split {split}: {count} rows but the counter says {expected}")
        if count and (int(max_slot) != int(count) - 1 or int(min_slot) != 0):
            problems.append(f"split {split}: slots {min_slot}..{max_slot} are not dense over {count} rows")
        tree_total = sumtree.total(conn, split, int(count)) if count else 0.0
        prio_total = conn.execute(
            select(func.coalesce(func.sum(_S.c.priority), 0.0)).where(_S.c.split == split)
        ).scalar_one()
        if abs(tree_total - float(prio_total)) > 1e-6 * max(1.0, float(prio_total)):
            problems.append(f"split {split}: priority tree sums to {tree_total:g}, rows to {float(prio_total):g}")
    if total_bytes != counters[st.BYTES]:
        problems.append(f"rows reference {total_bytes} blob bytes but the counter says {counters[st.BYTES]}")
    per_log = (
        select(_L.c.id, _L.c.samples, func.count(_S.c.id).label("n"), func.max(_S.c.log_slot).label("max_slot"))
        .select_from(_L.outerjoin(_S, _S.c.log_id == _L.c.id))
        .group_by(_L.c.id, _L.c.samples)
    )
    for row in conn.execute(per_log):
        if int(row.samples) != int(row.n):
            problems.append(f"log {row.id}: {row.n} rows but its record says {row.samples}")
        elif row.n and int(row.max_slot) != int(row.n) - 1:
            problems.append(f"log {row.id}: log slots are not dense")
    return problems


def check(engine: Engine, blobs: BlobStore) -> CheckReport:
    started = time.perf_counter()
    problems: list[str] = []
    with engine.connect() as conn:
        if conn.dialect.name == "sqlite":
            conn.exec_driver_sql("BEGIN")
        rows = conn.execute(select(_S.c.id, _S.c.blob_key, _S.c.x_star_key, _S.c.quarantined).order_by(_S.c.id)).all()
        problems.extend(_consistency(conn))
        conn.rollback()
    known = {k for row in rows for k in (row.blob_key, row.x_star_key) if k is not None}
    # Every blob a sound row names, each read once; from a bucket, many at a time (each read is a round trip).
    wanted = list(dict.fromkeys(k for r in rows if r.quarantined is None for k in (r.blob_key, r.x_star_key) if k))
    checked = dict(zip(wanted, blobs.problems(wanted), strict=True))
    quarantined: list[str] = []
    bad: dict[str, str] = {}
    for row in rows:
        if row.quarantined is not None:  # read around already; its blobs are kept as they were found
            quarantined.append(f"sample {row.id}: quarantined: {row.quarantined}")
            continue
        for kind, key in (("blob", row.blob_key), ("x_star", row.x_star_key)):
            if key is not None and checked[key] is not None:
                problems.append(f"sample {row.id}: {kind} {key[:12]} {checked[key]}")
                bad[key] = str(checked[key])
    orphans = sum(1 for key in blobs.keys() if key not in known)
    return CheckReport(
        ok=not problems,
        rows_checked=len(rows),
        blobs_checked=len(checked),
        problems=problems,
        orphan_blobs=orphans,
        seconds=time.perf_counter() - started,
        quarantined=quarantined,
        bad_blobs=bad,
    )


def referenced_keys(conn: Connection) -> set[str]:
    keys = {str(k) for k in conn.execute(select(_S.c.blob_key)).scalars()}
    keys.update(str(k) for k in conn.execute(select(_S.c.x_star_key).where(_S.c.x_star_key.is_not(None))).scalars())
    return keys


def rebuild_trees(conn: Connection) -> int:
    rebuilt = 0
    for split in SPLITS:
        priorities = np.array(
            conn.execute(select(_S.c.priority).where(_S.c.split == split).order_by(_S.c.slot)).scalars().all(),
            dtype=np.float64,
        )
        sumtree.rebuild(conn, split, priorities)
        rebuilt += 1
    return rebuilt


def vacuum_database(engine: Engine) -> str:
    """VACUUM outside any transaction (both databases refuse it inside one)."""
    if engine.dialect.name == "sqlite":
        with engine.connect() as conn:
            conn.exec_driver_sql("VACUUM")
        return "VACUUM"
    with engine.connect().execution_options(isolation_level="AUTOCOMMIT") as conn:
        conn.execute(text("VACUUM ANALYZE"))
    return "VACUUM ANALYZE"


def vacuum_report(sweep: SweepReport, trees: int, database: str, started: float) -> VacuumReport:
    """The sweep's figures (VacuumReport repeats its fields, flat, for the JSON answer), the trees and the VACUUM."""
    seconds = time.perf_counter() - started
    return VacuumReport(**asdict(sweep), priority_trees_rebuilt=trees, database=database, seconds=seconds)
