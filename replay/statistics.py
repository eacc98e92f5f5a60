"""Buffer statistics from SQL aggregates: one grouped scan of ``samples`` per log, combined per split and total.

Everything is summed by the database (counts, bytes, histogram bins as ``CASE`` sums, priorities); Python only
adds up one row per log. Pseudo-GT versions come from a GROUP BY on their index.
"""

from __future__ import annotations

import datetime as dt
import time
from dataclasses import dataclass, field
from typing import cast

from sqlalchemy import Connection, Table, func, select

from replay import state as st
from replay import sumtree
from replay.records import (
    SPLITS,
    BufferStats,
    Histogram,
    LabelSourceStats,
    LogStats,
    PseudoGtStats,
    SplitStats,
)
from replay.schema import LogRow, SampleRow

_S = cast(Table, SampleRow.__table__)
_L = cast(Table, LogRow.__table__)
HIST_BINS = 10
EDGES = [i / HIST_BINS for i in range(HIST_BINS + 1)]


def observed_bin(fraction: float) -> int:
    """The histogram bin of an observed fraction, the same comparisons as migration 0003's CASE."""
    for b in range(HIST_BINS - 1):
        if fraction < EDGES[b + 1]:
            return b
    return HIST_BINS - 1


def _histograms(conn: Connection) -> tuple[list[int], list[int]]:
    """Both observed-fraction histograms from one GROUP BY over their composite index."""
    past = [0] * HIST_BINS
    full = [0] * HIST_BINS
    query = select(_S.c.observed_past_bin, _S.c.observed_full_bin, func.count()).group_by(
        _S.c.observed_past_bin, _S.c.observed_full_bin
    )
    for b_past, b_full, n in conn.execute(query):
        past[int(b_past)] += int(n)
        full[int(b_full)] += int(n)
    return past, full


def _age(now: dt.datetime, when: dt.datetime | None) -> float | None:
    if when is None:
        return None
    if when.tzinfo is None:  # SQLite hands back naive UTC
        when = when.replace(tzinfo=dt.UTC)
    return max(0.0, (now - when).total_seconds())


@dataclass
class _Totals:
    logs: int = 0
    samples: int = 0
    sample_bytes: int = 0
    x_star_bytes: int = 0
    by_status: dict[str, int] = field(default_factory=dict)
    per_split: dict[str, dict[str, int]] = field(
        default_factory=lambda: {s: {"samples": 0, "logs": 0, "bytes": 0} for s in SPLITS}
    )
    per_log: list[LogStats] = field(default_factory=list)


def _totals_per_log(conn: Connection) -> _Totals:
    """The totals summed in Python from one aggregate row per log, keeping each log's figures."""
    # Every column here is in ix_samples_log_stats: the database aggregates the index, not the wide rows.
    per_log_query = select(
        _S.c.log_id,
        func.count().label("n"),
        func.sum(_S.c.blob_bytes).label("sample_bytes"),
        func.sum(_S.c.x_star_bytes).label("x_star_bytes"),
    ).group_by(_S.c.log_id)
    by_log = {int(r.log_id): r for r in conn.execute(per_log_query)}
    logs = conn.execute(select(_L.c.id, _L.c.sha256, _L.c.original_name, _L.c.split, _L.c.status).order_by(_L.c.id))
    t = _Totals()
    for log in logs:
        t.logs += 1
        t.by_status[log.status] = t.by_status.get(log.status, 0) + 1
        agg = by_log.get(int(log.id))
        count = int(agg.n) if agg is not None else 0
        log_sample_bytes = int(agg.sample_bytes or 0) if agg is not None else 0
        log_x_star_bytes = int(agg.x_star_bytes or 0) if agg is not None else 0
        acc = t.per_split.setdefault(log.split, {"samples": 0, "logs": 0, "bytes": 0})
        acc["logs"] += 1
        acc["samples"] += count
        acc["bytes"] += log_sample_bytes + log_x_star_bytes
        t.samples += count
        t.sample_bytes += log_sample_bytes
        t.x_star_bytes += log_x_star_bytes
        # Values straight from the database's own columns: constructed, not re-validated (10,000 logs add up).
        t.per_log.append(
            LogStats.model_construct(
                log_id=int(log.id),
                sha256=log.sha256,
                original_name=log.original_name,
                split=log.split,
                status=log.status,
                samples=count,
                bytes=log_sample_bytes + log_x_star_bytes,
            )
        )
    return t


def _totals(conn: Connection) -> _Totals:
    """The same totals without the per-log list, grouped by the database: a sample's split is its log's."""
    t = _Totals()
    for split, status, count in conn.execute(
        select(_L.c.split, _L.c.status, func.count()).group_by(_L.c.split, _L.c.status)
    ):
        t.logs += int(count)
        t.by_status[str(status)] = t.by_status.get(str(status), 0) + int(count)
        t.per_split.setdefault(str(split), {"samples": 0, "logs": 0, "bytes": 0})["logs"] += int(count)
    sums = select(
        _S.c.split,
        func.count(),
        func.coalesce(func.sum(_S.c.blob_bytes), 0),
        func.coalesce(func.sum(_S.c.x_star_bytes), 0),
    ).group_by(_S.c.split)
    for split, count, blob_bytes, x_star_bytes in conn.execute(sums):
        acc = t.per_split.setdefault(str(split), {"samples": 0, "logs": 0, "bytes": 0})
        acc["samples"] += int(count)
        acc["bytes"] += int(blob_bytes) + int(x_star_bytes)
        t.samples += int(count)
        t.sample_bytes += int(blob_bytes)
        t.x_star_bytes += int(x_star_bytes)
    return t


def compute(
    conn: Connection, capacity_samples: int | None, capacity_bytes: int | None, eviction: str, per_log: bool = True
) -> BufferStats:
    """Statistics of the whole buffer; without ``per_log`` the per-log list stays empty (the totals alone)."""
    started = time.perf_counter()
    totals = _totals_per_log(conn) if per_log else _totals(conn)
    by_status, split_acc, log_stats = totals.by_status, totals.per_split, totals.per_log
    n, sample_bytes, x_star_bytes, n_logs = totals.samples, totals.sample_bytes, totals.x_star_bytes, totals.logs
    # Every x_star carries a version (pseudo-GT model, or "input" when it came with the sample).
    versions = {
        str(v): int(c)
        for v, c in conn.execute(
            select(_S.c.pseudo_gt_version, func.count())
            .where(_S.c.pseudo_gt_version.is_not(None))
            .group_by(_S.c.pseudo_gt_version)
        )
    }
    sources: dict[tuple[str, str | None], dict[str, int]] = {}
    for source, version, split, count in conn.execute(
        select(_S.c.labels_source, _S.c.labeller_version, _S.c.split, func.count()).group_by(
            _S.c.labels_source, _S.c.labeller_version, _S.c.split
        )
    ):
        sources.setdefault((str(source), version), {})[str(split)] = int(count)
    label_sources = [
        LabelSourceStats(source=src, labeller_version=ver, samples=sum(splits.values()), per_split=splits)
        for (src, ver), splits in sorted(sources.items(), key=lambda kv: (kv[0][0], kv[0][1] or ""))
    ]
    # min/max per split walk the (split, priority) index, the sum is the priority tree's root path; the
    # oldest/newest rows come from the seq index.
    lows, highs = [], []
    prio_sum = 0.0
    for split in SPLITS:
        # Two single-aggregate queries: SQLite answers a lone min() or max() from the index, not both at once.
        low = conn.execute(select(func.min(_S.c.priority)).where(_S.c.split == split)).scalar_one()
        high = conn.execute(select(func.max(_S.c.priority)).where(_S.c.split == split)).scalar_one()
        if low is not None:
            lows.append(float(low))
            highs.append(float(high))
            prio_sum += sumtree.total(conn, split, split_acc[split]["samples"])
    oldest = conn.execute(select(_S.c.created_at).order_by(_S.c.seq).limit(1)).scalar_one_or_none()
    newest = conn.execute(select(_S.c.created_at).order_by(_S.c.seq.desc()).limit(1)).scalar_one_or_none()
    never = int(conn.execute(select(func.count()).where(_S.c.times_sampled == 0)).scalar_one())
    quarantined = int(conn.execute(select(func.count()).where(_S.c.quarantined.is_not(None))).scalar_one())
    times_total = int(conn.execute(select(func.coalesce(func.sum(_S.c.times_sampled), 0))).scalar_one())
    past, full = _histograms(conn)
    counters = st.load(conn)
    now = dt.datetime.now(dt.UTC)
    with_gt = sum(versions.values())
    return BufferStats(
        samples=n,
        logs=n_logs,
        logs_by_status=by_status,
        bytes=sample_bytes + x_star_bytes,
        sample_bytes=sample_bytes,
        x_star_bytes=x_star_bytes,
        mean_bytes_per_sample=sample_bytes / n if n else None,
        grid_size=counters[st.GRID_SIZE] or None,
        per_split={s: SplitStats(**v) for s, v in split_acc.items()},
        per_log=log_stats,
        observed=Histogram(edges=EDGES, past=past, full=full),
        label_sources=label_sources,
        pseudo_gt=PseudoGtStats(
            versions=versions,
            with_x_star=with_gt,
            without_x_star=n - with_gt,
            coverage=with_gt / n if n else 0.0,
        ),
        priority_min=min(lows) if lows else None,
        priority_max=max(highs) if highs else None,
        priority_mean=prio_sum / n if n else None,
        times_sampled_total=times_total,
        never_sampled=never,
        quarantined=quarantined,
        counters={k: counters[k] for k in (*st.COUNTERS, st.RESERVOIR_SEEN)},
        capacity_samples=capacity_samples,
        capacity_bytes=capacity_bytes,
        eviction=eviction,
        oldest_age_s=_age(now, oldest),
        newest_age_s=_age(now, newest),
        seconds=time.perf_counter() - started,
    )
