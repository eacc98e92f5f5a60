"""Statistical tests of the sampling strategies and of reservoir eviction (chi-square, fixed seeds)."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from scipy import stats as sps

from replay.buffer import BufferConfig, ReplayBuffer
from tests.replay.helpers import fake_sha, make_sample

DRAWS = 40  # batches of 32: 1,280 draws per test, 64 per sample on average


def _draw_counts(buf: ReplayBuffer, strategy: str, seed: int = 0) -> tuple[Counter[int], list[float]]:
    rng = np.random.default_rng(seed)
    counts: Counter[int] = Counter()
    weights: list[float] = []
    for _ in range(DRAWS):
        batch = buf.sample(32, strategy, rng=rng)
        counts.update(batch.ids)
        weights.extend(batch.weights.tolist())
    return counts, weights


@pytest.fixture
def filled(db_url: str, data_dir: Path) -> ReplayBuffer:
    buf = ReplayBuffer(db_url, data_dir / "blobs", BufferConfig(val_fraction=0.0))
    small = buf.register_log(fake_sha("small"), "small", 1)
    big = buf.register_log(fake_sha("big"), "big", 1)
    buf.add(small.id, [make_sample(i) for i in range(4)])
    buf.add(big.id, [make_sample(i) for i in range(4, 20)])
    yield buf
    buf.close()


def test_uniform_is_uniform(filled: ReplayBuffer) -> None:
    counts, weights = _draw_counts(filled, "uniform")
    ids = filled.ids()
    observed = [counts[i] for i in ids]
    assert sps.chisquare(observed).pvalue > 0.001
    assert set(weights) == {1.0}
    assert filled.stats().counters["sampled"] == DRAWS * 32


def test_prioritized_follows_priorities(filled: ReplayBuffer) -> None:
    ids = filled.ids()
    losses = np.linspace(0.3, 6.0, len(ids))
    filled.update_priorities(ids, losses)
    priorities = (np.abs(losses) + filled.config.priority_eps) ** filled.config.priority_alpha
    counts, weights = _draw_counts(filled, "prioritized")
    observed = np.array([counts[i] for i in ids])
    expected = priorities / priorities.sum() * observed.sum()
    assert sps.chisquare(observed, expected).pvalue > 0.001
    # Importance weights (n P)^-beta / max: at most 1, and smaller for the high-priority samples.
    assert max(weights) <= 1.0 and min(weights) > 0.0
    # The highest-loss ids must be drawn far more than the lowest.
    assert observed[-1] > 2 * observed[0]


def test_prioritized_after_eviction_and_reopen(db_url: str, data_dir: Path) -> None:
    """The priority tree follows slot moves on eviction and is read back from the database after a restart."""
    kwargs = {"capacity_samples": 12, "eviction": "fifo", "val_fraction": 0.0}
    with ReplayBuffer(db_url, data_dir / "blobs", BufferConfig(**kwargs)) as buf:
        log = buf.register_log(fake_sha("a"), "a", 1)
        ids = buf.add(log.id, [make_sample(i) for i in range(12)])
        buf.update_priorities(ids, np.arange(12.0))
        buf.add(log.id, [make_sample(i) for i in range(12, 16)])  # evicts the 4 oldest (lowest losses)
    with ReplayBuffer(db_url, data_dir / "blobs", BufferConfig(**kwargs)) as buf:
        assert buf.check().ok
        kept = buf.ids()
        with buf.engine.connect() as conn:
            from sqlalchemy import select

            from replay.schema import SampleRow

            prio = dict(conn.execute(select(SampleRow.id, SampleRow.priority)).all())
        counts, _ = _draw_counts(buf, "prioritized", seed=3)
        observed = np.array([counts[i] for i in kept])
        p = np.array([prio[i] for i in kept])
        assert sps.chisquare(observed, p / p.sum() * observed.sum()).pvalue > 0.001


def test_balanced_gives_each_log_an_equal_share(filled: ReplayBuffer) -> None:
    counts, _ = _draw_counts(filled, "balanced")
    small_ids = set(filled.ids(log_id=1))
    small = sum(c for i, c in counts.items() if i in small_ids)
    total = sum(counts.values())
    assert sps.binomtest(small, total, 0.5).pvalue > 0.001  # 4 of 20 samples, half the draws
    observed = [counts[i] for i in sorted(small_ids)]
    assert sps.chisquare(observed).pvalue > 0.001  # uniform within the log


def test_recency_prefers_recent_samples(filled: ReplayBuffer) -> None:
    counts, _ = _draw_counts(filled, "recency")
    ids = filled.ids()  # insertion order
    newest, oldest = ids[-5:], ids[:5]
    assert sum(counts[i] for i in newest) > 3 * sum(counts[i] for i in oldest)
    assert all(counts[i] > 0 for i in ids[-3:])
    # Half-life a quarter of the span: the newest quarter draws about half of everything.
    quarter = sum(counts[i] for i in ids[-5:]) / sum(counts.values())
    assert 0.35 < quarter < 0.65


def test_reservoir_keeps_early_logs_after_heavy_eviction(db_url: str, data_dir: Path) -> None:
    """10 logs of 10 samples into a reservoir of 10: every log keeps 1 sample on average (FIFO: only the last)."""
    capacity, logs, per_log, seeds = 10, 10, 10, 4
    totals = np.zeros(logs)
    for seed in range(seeds):
        with ReplayBuffer(
            db_url,
            data_dir / f"b{seed}",
            BufferConfig(capacity_samples=capacity, eviction="reservoir", seed=seed, val_fraction=0.0),
        ) as buf:
            log_ids = []
            for k in range(logs):
                log = buf.register_log(fake_sha(f"s{seed}-{k}"), f"{k}", 1)
                log_ids.append(log.id)
                buf.add(log.id, [make_sample(100_000 * (seed + 1) + 1000 * k + i) for i in range(per_log)])
            stats = buf.stats()
            assert stats.samples == capacity
            assert stats.counters["reservoir_seen"] == logs * per_log
            assert stats.counters["inserted"] - stats.counters["evicted"] == capacity
            held = {s.log_id: s.samples for s in stats.per_log}
            totals += np.array([held[i] for i in log_ids])
            assert buf.check().ok
            _empty(buf)  # the test database is shared by the seeds: start each from nothing
    assert totals[:5].sum() > 0  # the early logs are still represented
    assert sps.chisquare(totals).pvalue > 0.001


def _empty(buf: ReplayBuffer) -> None:
    from sqlalchemy import delete

    from replay.schema import BufferStateRow, LogRow, PriorityNodeRow, SampleRow

    with buf.engine.begin() as conn:
        for table in (SampleRow, PriorityNodeRow, LogRow, BufferStateRow):
            conn.execute(delete(table))
