"""Concurrency on PostgreSQL: 4 writer processes and 2 samplers at once; no errors, no duplicate rows, exact
statistics. The default run is short; the ``slow`` variant runs the issue's full 20 seconds."""

from __future__ import annotations

import multiprocessing as mp
import time
import traceback
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import func, select

from replay.buffer import BufferConfig, ReplayBuffer
from replay.schema import SampleRow
from tests.replay.helpers import fake_sha, make_sample

WRITERS, SAMPLERS = 4, 2
SHARED = 30  # samples every writer also offers: the buffer must store each once


def _writer(url: str, blob_dir: str, index: int, seconds: float, out: Connection) -> None:
    try:
        buf = ReplayBuffer(url, blob_dir, BufferConfig(val_fraction=0.0))
        shared_log = buf.register_log(fake_sha("shared"), "shared", 1)  # all writers race to register it
        own = buf.register_log(fake_sha(f"writer{index}"), f"writer{index}", 1)
        offered = 0
        k = 0
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            batch = [make_sample(1_000_000 * (index + 1) + k + i) for i in range(4)]
            buf.add(own.id, batch)
            offered += len(batch)
            k += 4
            if k % 16 == 0:
                buf.update_priorities(buf.ids(log_id=own.id)[-4:], [1.0, 2.0, 3.0, 4.0])
        shared = [make_sample(i) for i in range(SHARED)]
        for start in range(0, SHARED, 5):
            buf.add(shared_log.id, shared[start : start + 5])
        out.send(("ok", offered, k))
    except BaseException:
        out.send(("error", traceback.format_exc()))


def _sampler(url: str, blob_dir: str, seconds: float, out: Connection) -> None:
    try:
        buf = ReplayBuffer(url, blob_dir, BufferConfig(val_fraction=0.0))
        rng = np.random.default_rng()
        drawn = calls = 0
        deadline = time.monotonic() + seconds
        strategies = ("uniform", "prioritized", "balanced", "recency")
        hard_stop = deadline + 60.0
        # Until the deadline, and in any case until one batch was drawn (a loaded box may be slow to fill up).
        while (time.monotonic() < deadline or calls == 0) and time.monotonic() < hard_stop:
            try:
                batch = buf.sample(8, strategies[calls % 4], rng=rng)
            except Exception as exc:  # only an empty buffer at the very start is acceptable
                if type(exc).__name__ != "EmptyBufferError":
                    raise
                time.sleep(0.05)
                continue
            assert batch.x_past.shape[0] == 8 and np.isfinite(batch.x_past).all()
            drawn += 8
            calls += 1
        out.send(("ok", drawn, calls))
    except BaseException:
        out.send(("error", traceback.format_exc()))


def _run(pg_url: str, data_dir: Path, seconds: float) -> None:
    ctx = mp.get_context("fork")
    blob_dir = str(data_dir / "blobs")
    ReplayBuffer(pg_url, blob_dir, BufferConfig(val_fraction=0.0)).close()  # migrate once up front
    pipes, procs = [], []
    for i in range(WRITERS):
        recv, send = ctx.Pipe(duplex=False)
        procs.append(ctx.Process(target=_writer, args=(pg_url, blob_dir, i, seconds, send)))
        pipes.append(("writer", recv))
    for _ in range(SAMPLERS):
        recv, send = ctx.Pipe(duplex=False)
        procs.append(ctx.Process(target=_sampler, args=(pg_url, blob_dir, seconds, send)))
        pipes.append(("sampler", recv))
    for p in procs:
        p.start()
    results = []
    for (kind, recv), p in zip(pipes, procs, strict=True):
        assert recv.poll(seconds + 120), f"{kind} hung"
        results.append((kind, recv.recv()))
        p.join(30)
        assert p.exitcode == 0
    errors = [r[1] for _, r in results if r[0] == "error"]
    assert not errors, errors[0]
    own = sum(r[1] for kind, r in results if kind == "writer")
    drawn = sum(r[1] for kind, r in results if kind == "sampler")
    calls = sum(r[2] for kind, r in results if kind == "sampler")
    assert drawn > 0
    with ReplayBuffer(pg_url, blob_dir, BufferConfig(val_fraction=0.0)) as buf:
        stats = buf.stats()
        with buf.engine.connect() as conn:
            rows = conn.execute(select(func.count(), func.count(func.distinct(SampleRow.content_hash)))).one()
        assert rows[0] == rows[1] == own + SHARED  # no duplicate rows
        assert stats.samples == own + SHARED
        assert stats.counters["inserted"] == own + SHARED
        assert stats.counters["duplicates"] == (WRITERS - 1) * SHARED
        assert stats.counters["sampled"] == drawn and stats.counters["sample_calls"] == calls
        assert stats.times_sampled_total == drawn  # a row drawn twice in a batch counts twice
        assert len(buf.logs()) == WRITERS + 1
        assert {s.original_name: s.samples for s in stats.per_log}["shared"] == SHARED
        report = buf.check()
        assert report.ok, report.problems
        assert report.orphan_blobs == 0


def test_pg_four_writers_two_samplers(pg_url: str, data_dir: Path) -> None:
    _run(pg_url, data_dir, seconds=4.0)


@pytest.mark.slow
def test_pg_four_writers_two_samplers_20s(pg_url: str, data_dir: Path) -> None:
    _run(pg_url, data_dir, seconds=20.0)
