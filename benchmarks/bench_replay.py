"""Replay buffer speed at 256² against an in-memory numpy ring buffer measured in the same run.

Figures: insert samples/s (batches of 16, blobs fsynced), sampling samples/s (batches of 32, uniform and
prioritized), ``stats()`` milliseconds with 100,000 rows, bytes per 256² sample on disk; each on SQLite and on
PostgreSQL (127.0.0.1:5432, a temporary database). Targets (issue 4, SQLite): insert >= 200/s, sampling
>= 1,000/s, stats <= 50 ms at 100,000 rows.

The 100,000 rows for ``stats()`` are bulk-inserted with SQL (realistic column values, a few shared blob keys):
``stats()`` reads no blob, and writing 100,000 real 256² blobs would take minutes and gigabytes on this box.
"""

from __future__ import annotations

import datetime as dt
import os
import shutil
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from sqlalchemy import insert, text

from benchmarks._results import record
from benchmarks._setup import road_sample, scratch_database
from perception.grid import N_CHANNELS
from perception.sample import BevSample
from replay import maintenance
from replay.buffer import BufferConfig, ReplayBuffer
from replay.schema import LogRow, SampleRow

SIZE = 256
PG_ADMIN_URL = os.environ.get("PWM_BENCH_PG_ADMIN_URL", "postgresql+psycopg://root@127.0.0.1:5432/postgres")


class NumpyRing:
    """The anchor: a preallocated in-memory float32 ring buffer (no durability, no index)."""

    def __init__(self, capacity: int) -> None:
        self.past = np.zeros((capacity, N_CHANNELS, SIZE, SIZE), dtype=np.float32)
        self.full = np.zeros_like(self.past)
        self.n = 0

    def add(self, sample: BevSample) -> None:
        slot = self.n % len(self.past)
        self.past[slot] = sample.x_past
        self.full[slot] = sample.x_full
        self.n += 1

    def sample(self, batch: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        idx = rng.integers(0, min(self.n, len(self.past)), size=batch)
        return self.past[idx], self.full[idx]


def ring_figures(samples: list[BevSample], batches: int) -> tuple[float, float]:
    ring = NumpyRing(min(len(samples), 48))
    start = time.perf_counter()
    for s in samples:
        ring.add(s)
    insert_rate = len(samples) / (time.perf_counter() - start)
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    for _ in range(batches):
        ring.sample(32, rng)
    return insert_rate, batches * 32 / (time.perf_counter() - start)


@contextmanager
def backend(name: str) -> Iterator[str]:
    if name == "sqlite":
        folder = Path(tempfile.mkdtemp(prefix="pwm-bench-"))
        try:
            yield f"sqlite:///{folder / 'pwm.db'}"
        finally:
            shutil.rmtree(folder, ignore_errors=True)
        return
    with scratch_database(PG_ADMIN_URL) as url:
        yield url


def fill_rows(buffer: ReplayBuffer, rows: int) -> None:
    """Bulk rows for the stats() timing (see the module docstring)."""
    rng = np.random.default_rng(0)
    now = dt.datetime.now(dt.UTC)
    with buffer.engine.begin() as conn:
        log_ids = []
        for k in range(20):
            result = conn.execute(
                insert(LogRow.__table__)
                .values(
                    sha256=f"{k:064x}",
                    original_name=f"log{k}.mcap",
                    path=None,
                    size_bytes=1,
                    status="ok",
                    split="val" if k % 5 == 0 else "train",
                    world=None,
                    frames=rows // 20,
                    frames_skipped=0,
                    samples=rows // 20,
                    path_length_m=1.0,
                    progress=1.0,
                    error=None,
                    info={},
                    created_at=now,
                    updated_at=now,
                )
                .returning(LogRow.__table__.c.id)
            )
            log_ids.append(int(result.scalar_one()))
        chunk = 10_000
        for start in range(0, rows, chunk):
            batch = []
            for i in range(start, min(rows, start + chunk)):
                k = i % 20
                batch.append(
                    {
                        "log_id": log_ids[k],
                        "seq": i,
                        "slot": i,
                        "log_slot": i // 20,
                        "content_hash": f"{i:064x}",
                        "frame_index": i // 20,
                        "timestamp_ns": i,
                        "pose_x": 0.0,
                        "pose_y": 0.0,
                        "pose_yaw": 0.0,
                        "split": "val" if k % 5 == 0 else "train",
                        "grid_size": SIZE,
                        "observed_past": float(rng.random()),
                        "observed_full": float(rng.random()),
                        "observed_past_bin": i % 10,
                        "observed_full_bin": (i // 10) % 10,
                        "labels_source": "labels",
                        "odometry": "kiss-icp",
                        "extras": {},
                        "blob_key": f"{i % 97:064x}",
                        "blob_bytes": 40_000,
                        "x_star_key": f"{i % 89:064x}" if i % 3 == 0 else None,
                        "x_star_bytes": 20_000 if i % 3 == 0 else 0,
                        "pseudo_gt_version": "v1" if i % 3 == 0 else None,
                        "priority": float(rng.random()),
                        "times_sampled": int(i % 4),
                        "last_loss": None,
                        "created_at": now,
                    }
                )
            conn.execute(insert(SampleRow.__table__), batch)
        maintenance.rebuild_trees(conn)
    if buffer.engine.dialect.name == "postgresql":
        # What autovacuum does soon after a bulk load: the visibility map lets the aggregates scan indexes only.
        with buffer.engine.connect().execution_options(isolation_level="AUTOCOMMIT") as conn:
            conn.execute(text("VACUUM ANALYZE"))


def measure(name: str, samples: list[BevSample], batches: int, stat_rows: int, ring: tuple[float, float]) -> None:
    ring_insert, ring_sample = ring
    with backend(name) as url:
        blob_dir = Path(tempfile.mkdtemp(prefix="pwm-bench-blobs-"))
        try:
            with ReplayBuffer(url, blob_dir, BufferConfig(val_fraction=0.0)) as buf:
                log = buf.register_log(f"{abs(hash(name)):064x}"[-64:], "bench.mcap", 1)
                start = time.perf_counter()
                for i in range(0, len(samples), 16):
                    buf.add(log.id, samples[i : i + 16])
                insert_rate = len(samples) / (time.perf_counter() - start)
                stats = buf.stats()
                per_sample = stats.sample_bytes / stats.samples
                rng = np.random.default_rng(1)
                rates = {}
                for strategy in ("uniform", "prioritized"):
                    buf.sample(32, strategy, rng=rng)  # warm the caches once
                    start = time.perf_counter()
                    for _ in range(batches):
                        buf.sample(32, strategy, rng=rng)
                    rates[strategy] = batches * 32 / (time.perf_counter() - start)
            record(
                f"replay insert ({name})",
                insert_rate,
                "samples/s",
                baseline="in-memory numpy ring",
                baseline_value=ring_insert,
                note=f"{len(samples)} samples of 256²",
            )
            for strategy, rate in rates.items():
                record(
                    f"replay sample {strategy} ({name})",
                    rate,
                    "samples/s",
                    baseline="in-memory numpy ring",
                    baseline_value=ring_sample,
                    note="batches of 32",
                )
            print(
                f"[{name}] insert {insert_rate:8.1f} samples/s   ratio to numpy ring {insert_rate / ring_insert:.4f}"
                f"   (target >= 200/s: {'ok' if insert_rate >= 200 else 'MISSED'})"
            )
            for strategy, rate in rates.items():
                print(
                    f"[{name}] sample {strategy:<11} {rate:8.1f} samples/s   ratio to numpy ring "
                    f"{rate / ring_sample:.4f}   (target >= 1000/s: {'ok' if rate >= 1000 else 'MISSED'})"
                )
            print(
                f"[{name}] bytes per 256² sample on disk {per_sample:,.0f} "
                f"(float32 x_past + x_full would be {2 * N_CHANNELS * SIZE * SIZE * 4:,})"
            )
        finally:
            shutil.rmtree(blob_dir, ignore_errors=True)
    with backend(name) as url:
        blob_dir = Path(tempfile.mkdtemp(prefix="pwm-bench-blobs-"))
        try:
            with ReplayBuffer(url, blob_dir, BufferConfig(val_fraction=0.0)) as buf:
                fill_rows(buf, stat_rows)
                buf.stats()
                timings = []
                for _ in range(5):
                    start = time.perf_counter()
                    stats = buf.stats()
                    timings.append(time.perf_counter() - start)
                assert stats.samples == stat_rows
                best = min(timings) * 1e3
                # The ring's equivalent "statistics" is a numpy pass over its 100,000 observed fractions.
                fractions = np.random.default_rng(0).random(stat_rows)
                start = time.perf_counter()
                np.histogram(fractions, bins=10, range=(0, 1))
                ring_ms = (time.perf_counter() - start) * 1e3
            print(
                f"[{name}] stats() with {stat_rows:,} rows {best:6.1f} ms (median {np.median(timings) * 1e3:.1f})"
                f"   ratio to a numpy histogram {best / ring_ms:.1f}"
                f"   (target <= 50 ms: {'ok' if best <= 50 else 'MISSED'})"
            )
        finally:
            shutil.rmtree(blob_dir, ignore_errors=True)


def main(quick: bool) -> None:
    n = 64 if quick else 400
    batches = 10 if quick else 40
    stat_rows = 100_000
    samples = [road_sample(i) for i in range(n)]
    ring = ring_figures(samples, batches)
    print(f"[numpy ring] insert {ring[0]:8.1f} samples/s   sample {ring[1]:8.1f} samples/s (float32, batches of 32)")
    for name in ("sqlite", "postgres"):
        measure(name, samples, batches, stat_rows, ring)
