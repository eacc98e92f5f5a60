"""Crash safety: a child inserting in a loop is SIGKILLed at random moments; every time, ``check`` passes and
the counts add up, and every insert the child saw committed is there."""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import signal
import time
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np

from replay.buffer import BufferConfig, ReplayBuffer
from tests.replay.helpers import fake_sha, make_sample

KILLS = 20
CAPACITY = 25  # small, so kills also land inside evictions and blob deletions


def _inserter(url: str, blob_dir: str, start: int, report: Connection) -> None:
    buf = ReplayBuffer(url, blob_dir, BufferConfig(capacity_samples=CAPACITY, eviction="fifo", val_fraction=0.0))
    log = buf.register_log(fake_sha("crash"), "crash.mcap", 1)
    report.send(("ready", start))
    k = start
    while True:
        ids = buf.add(log.id, [make_sample(k + i) for i in range(3)])
        k += 3
        report.send(("committed", k, ids))
        if k % 9 == 0:
            buf.update_priorities(ids, [float(k % 7)] * len(ids))


def test_sigkill_at_random_moments_never_breaks_the_buffer(db_url: str, data_dir: Path) -> None:
    ctx = mp.get_context("fork")  # the parent has imported everything: a child starts in milliseconds
    rng = np.random.default_rng(1234)
    blob_dir = data_dir / "blobs"
    next_sample = 0
    confirmed = 0  # batches the children reported committed
    for kill in range(KILLS):
        parent_end, child_end = ctx.Pipe(duplex=False)
        child = ctx.Process(target=_inserter, args=(db_url, str(blob_dir), next_sample, child_end), daemon=True)
        child.start()
        child_end.close()
        assert parent_end.poll(60), "the inserter did not start"
        parent_end.recv()
        messages = []
        if kill % 2 == 0:
            # Every other child first commits once (however loaded the box), so the children make progress;
            # the others die anywhere, start-up and first insert included.
            assert parent_end.poll(60), "the inserter committed nothing"
            messages.append(parent_end.recv())
        time.sleep(float(rng.uniform(0.02, 0.25)))
        os.kill(child.pid, signal.SIGKILL)
        child.join(10)
        assert child.exitcode == -signal.SIGKILL
        while parent_end.poll():
            try:
                messages.append(parent_end.recv())
            except (EOFError, OSError, ValueError, pickle.UnpicklingError):
                break  # a message cut short by the kill
        parent_end.close()
        last_ids: list[int] = []
        for message in messages:
            if message[0] == "committed":
                next_sample = message[1]
                last_ids = message[2]
                confirmed += 1
        next_sample += 3  # the batch in flight may or may not have committed: never reuse its samples
        with ReplayBuffer(db_url, blob_dir, BufferConfig(capacity_samples=CAPACITY, val_fraction=0.0)) as buf:
            report = buf.check()
            assert report.ok, report.problems
            stats = buf.stats()
            held = set(buf.ids())
            assert stats.samples == len(held) <= CAPACITY
            assert stats.counters["inserted"] - stats.counters["evicted"] == stats.samples
            assert stats.bytes == sum(p.stat().st_size for p in _blob_files(blob_dir) if p.name in _keys(buf))
            # The newest batch the child saw committed is durable (FIFO would only evict it after newer ones).
            assert set(last_ids) <= held
    with ReplayBuffer(db_url, blob_dir, BufferConfig(capacity_samples=CAPACITY, val_fraction=0.0)) as buf:
        buf.vacuum()
        report = buf.check()
        assert report.ok and report.orphan_blobs == 0
        assert not any(p.name.startswith(".tmp-") for p in _blob_files(blob_dir))
        assert confirmed >= KILLS // 2
        assert buf.stats().counters["inserted"] >= 3 * confirmed  # every confirmed batch was really inserted


def _blob_files(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.is_file() and p.name != ".writer.lock"]


def _keys(buf: ReplayBuffer) -> set[str]:
    from sqlalchemy import select

    from replay.schema import SampleRow

    with buf.engine.connect() as conn:
        return set(conn.execute(select(SampleRow.blob_key)).scalars())
