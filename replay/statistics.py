"""Buffer statistics from SQL aggregates: one grouped scan of ``samples`` per log, combined per split and total.

Everything is summed by the database (counts, bytes, histogram bins as ``CASE`` sums, priorities); Python only
adds up one row per log. Pseudo-GT versions come from a GROUP BY on their index.
"""

from __future__ import annotations

import datetime as dt
import time
from typing import Any

from sqlalchemy import Connection, case, func, select

from replay import state as st
from replay.records import (
    SPLITS,
    BufferStats,
    Histogram,
    LogStats,
    PseudoGtStats,
    SplitStats,
)
from replay.schema import LogRow, SampleRow

_S = SampleRow.__table__
_L = LogRow.__table__
HIST_BINS = 10
EDGES = [i / HIST_BINS for i in range(HIST_BINS + 1)]


def _bin_sums(column: Any, prefix: str) -> list[Any]:
    # Explicit CASE bins: portable (no floor() on every SQLite build; PostgreSQL's integer cast rounds).
    sums = []
    for b in range(HIST_BINS):
        upper = column < EDGES[b + 1] if b < HIST_BINS - 1 else column >= EDGES[b]
        cond = (column >= EDGES[b]) & upper if b > 0 else upper
        sums.append(func.sum(case((cond, 1), else_=0)).label(f"{prefix}{b}"))
    return sums


def _age(now: dt.datetime, when: dt.datetime | None) -> float | None:
    if when is None:
        return None
    if when.tzinfo is None:  # SQLite hands back naive UTC
        when = when.replace(tzinfo=dt.UTC)
    return max(0.0, (now - when).total_seconds())


def compute(
    conn: Connection, capacity_samples: int | None, capacity_bytes: int | None, eviction: str
) -> BufferStats:
    started = time.perf_counter()
    per_log_query = (
        select(
            _S.c.log_id,
            func.count().label("n"),
            func.sum(_S.c.blob_bytes).label("sample_bytes"),
            func.sum(_S.c.x_star_bytes).label("x_star_bytes"),
            func.sum(case((_S.c.x_star_key.is_not(None), 1), else_=0)).label("with_x_star"),
            func.avg(_S.c.observed_past).label("mean_observed_past"),
            func.avg(_S.c.priority).label("mean_priority"),
            func.min(_S.c.priority).label("min_priority"),
            func.max(_S.c.priority).label("max_priority"),
            func.sum(_S.c.priority).label("sum_priority"),
            func.sum(_S.c.times_sampled).label("times_sampled"),
            func.sum(case((_S.c.times_sampled == 0, 1), else_=0)).label("never_sampled"),
            func.min(_S.c.created_at).label("oldest"),
            func.max(_S.c.created_at).label("newest"),
            func.max(_S.c.grid_size).label("grid_size"),
            *_bin_sums(_S.c.observed_past, "p"),
            *_bin_sums(_S.c.observed_full, "f"),
        )
        .group_by(_S.c.log_id)
    )
    per_log = {int(r.log_id): r for r in conn.execute(per_log_query)}
    logs = conn.execute(select(_L.c.id, _L.c.sha256, _L.c.original_name, _L.c.split, _L.c.status).order_by(_L.c.id))
    by_status: dict[str, int] = {}
    split_acc = {s: {"samples": 0, "logs": 0, "bytes": 0} for s in SPLITS}
    log_stats: list[LogStats] = []
    past = [0] * HIST_BINS
    full = [0] * HIST_BINS
    totals = {"samples": 0, "sample_bytes": 0, "x_star_bytes": 0, "with_x_star": 0, "times": 0, "never": 0}
    prio_sum = 0.0
    prio_min: float | None = None
    prio_max: float | None = None
    oldest: dt.datetime | None = None
    newest: dt.datetime | None = None
    grid_size: int | None = None
    n_logs = 0
    for log in logs:
        n_logs += 1
        by_status[log.status] = by_status.get(log.status, 0) + 1
        agg = per_log.get(int(log.id))
        count = int(agg.n) if agg is not None else 0
        nbytes = int(agg.sample_bytes or 0) + int(agg.x_star_bytes or 0) if agg is not None else 0
        acc = split_acc.setdefault(log.split, {"samples": 0, "logs": 0, "bytes": 0})
        acc["logs"] += 1
        acc["samples"] += count
        acc["bytes"] += nbytes
        log_stats.append(
            LogStats(
                log_id=int(log.id),
                sha256=log.sha256,
                original_name=log.original_name,
                split=log.split,
                status=log.status,
                samples=count,
                bytes=nbytes,
                mean_observed_past=float(agg.mean_observed_past) if agg is not None else None,
                mean_priority=float(agg.mean_priority) if agg is not None else None,
                times_sampled=int(agg.times_sampled or 0) if agg is not None else 0,
            )
        )
        if agg is None:
            continue
        totals["samples"] += count
        totals["sample_bytes"] += int(agg.sample_bytes or 0)
        totals["x_star_bytes"] += int(agg.x_star_bytes or 0)
        totals["with_x_star"] += int(agg.with_x_star or 0)
        totals["times"] += int(agg.times_sampled or 0)
        totals["never"] += int(agg.never_sampled or 0)
        prio_sum += float(agg.sum_priority or 0.0)
        prio_min = float(agg.min_priority) if prio_min is None else min(prio_min, float(agg.min_priority))
        prio_max = float(agg.max_priority) if prio_max is None else max(prio_max, float(agg.max_priority))
        oldest = agg.oldest if oldest is None else min(oldest, agg.oldest)
        newest = agg.newest if newest is None else max(newest, agg.newest)
        grid_size = int(agg.grid_size)
        for b in range(HIST_BINS):
            past[b] += int(getattr(agg, f"p{b}") or 0)
            full[b] += int(getattr(agg, f"f{b}") or 0)
    versions = {
        str(v): int(c)
        for v, c in conn.execute(
            select(_S.c.pseudo_gt_version, func.count())
            .where(_S.c.pseudo_gt_version.is_not(None))
            .group_by(_S.c.pseudo_gt_version)
        )
    }
    counters = st.load(conn)
    n = totals["samples"]
    now = dt.datetime.now(dt.UTC)
    with_gt = sum(versions.values())
    return BufferStats(
        samples=n,
        logs=n_logs,
        logs_by_status=by_status,
        bytes=totals["sample_bytes"] + totals["x_star_bytes"],
        sample_bytes=totals["sample_bytes"],
        x_star_bytes=totals["x_star_bytes"],
        mean_bytes_per_sample=totals["sample_bytes"] / n if n else None,
        grid_size=grid_size,
        per_split={s: SplitStats(**v) for s, v in split_acc.items()},
        per_log=log_stats,
        observed=Histogram(edges=EDGES, past=past, full=full),
        pseudo_gt=PseudoGtStats(
            versions=versions,
            with_x_star=totals["with_x_star"],
            without_x_star=n - totals["with_x_star"],
            coverage=with_gt / n if n else 0.0,
        ),
        priority_min=prio_min,
        priority_max=prio_max,
        priority_mean=prio_sum / n if n else None,
        times_sampled_total=totals["times"],
        never_sampled=totals["never"],
        counters={k: counters[k] for k in (*st.COUNTERS, st.RESERVOIR_SEEN)},
        capacity_samples=capacity_samples,
        capacity_bytes=capacity_bytes,
        eviction=eviction,
        oldest_age_s=_age(now, oldest),
        newest_age_s=_age(now, newest),
        seconds=time.perf_counter() - started,
    )


