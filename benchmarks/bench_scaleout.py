"""Past one machine, in one run: world-model training steps/s with the replay buffer's blobs in a SeaweedFS bucket
against the local blob folder, the object-store requests a training step costs, and ``POST /v1/sample``
throughput with 2 ``pwm serve`` replicas against 1.

Training is the product's: the default recipe (``bev64-s2d``, batch 8, 64² samples) through ``train_world_model``
on a ``ReplayMixSource`` over a SQLite buffer, every batch drawn, fetched and sha256-checked from the store as a
round's fine-tune does. The two stores alternate (local, S3, local, S3) so a drift of the shared machine's load
hits both, after one warm-up step each; each figure is the median of its runs. The batch fetch alone
(``next_batch``) is timed the same way: it says how much of a step the store costs. Target (issue 30): S3 at least
0.9x local.

Replicas: each its own data folder and the shipped base model; 4 client threads post requests of n = 4 (binary),
spread round-robin over the replicas. Report only: on 2 cores two replicas share the CPU one had, so the ratio
shows contention, not scale. SeaweedFS runs on this machine, so the bucket costs round trips and the server's
CPU, not a network.
"""

from __future__ import annotations

import io
import shutil
import statistics
import tempfile
import time
from collections.abc import Sequence
from contextlib import ExitStack
from pathlib import Path

import numpy as np

from benchmarks._counting_store import CountingStore
from benchmarks._results import record
from benchmarks._setup import road_sample
from benchmarks.bench_api import _state, post_load, serve_process
from replay.buffer import BufferConfig, ReplayBuffer
from service.continual import ReplayMixSource
from storage import ObjectStore, open_store
from storage.seaweedfs import start_seaweedfs

CLIENTS = 4
SAMPLES_PER_REQUEST = 4


def filled_buffer(folder: Path, blobs: Path | ObjectStore, count: int) -> ReplayBuffer:
    """A SQLite buffer in ``folder`` holding ``count`` samples (inserted in batches of 16), blobs in ``blobs``."""
    folder.mkdir(parents=True, exist_ok=True)
    buffer = ReplayBuffer(f"sqlite:///{folder / 'bench.db'}", blobs, BufferConfig(val_fraction=0.0))
    log = buffer.register_log(f"{count:064x}", "bench.mcap", 1)
    samples = [road_sample(i, 64) for i in range(count)]
    for i in range(0, count, 16):
        buffer.add(log.id, samples[i : i + 16])
    return buffer


def _train_steps_per_s(buffer: ReplayBuffer, steps: int, out: Path) -> float:
    from worldmodel.recipe import DEFAULT_RECIPE
    from worldmodel.train import train_world_model

    config = DEFAULT_RECIPE.train_config(steps=steps, device="cpu", checkpoint_every=0, log_every=steps)
    result = train_world_model(ReplayMixSource(buffer, [], 0.0, seed=0), config, out)
    shutil.rmtree(out, ignore_errors=True)
    return result.steps_per_s


def _fetch_batches_per_s(buffer: ReplayBuffer, batches: int, batch_size: int) -> float:
    source = ReplayMixSource(buffer, [], 0.0, seed=1)
    source.next_batch(batch_size)  # warm: connections, SQLite pages
    start = time.perf_counter()
    for _ in range(batches):
        source.next_batch(batch_size)
    return batches / (time.perf_counter() - start)


def _training(work: Path, bucket: ObjectStore, quick: bool) -> None:
    from worldmodel.recipe import DEFAULT_RECIPE

    count, steps, rounds = (48, 2, 1) if quick else (256, 8, 2)
    batch = DEFAULT_RECIPE.batch_size
    counted = CountingStore(bucket.child("blobs"))
    buffers = {
        "local": filled_buffer(work / "local", work / "local" / "blobs", count),
        "s3": filled_buffer(work / "s3", counted, count),
    }
    try:
        steps_per_s: dict[str, list[float]] = {name: [] for name in buffers}
        fetch: dict[str, list[float]] = {name: [] for name in buffers}
        gets_per_step: list[float] = []
        for name, buffer in buffers.items():  # warm: torch's first steps, the page cache, the connection pool
            _train_steps_per_s(buffer, 1, work / f"warm-{name}")
        for r in range(rounds):
            for name, buffer in buffers.items():
                before = counted.counts["get"]
                steps_per_s[name].append(_train_steps_per_s(buffer, steps, work / f"run-{name}-{r}"))
                if name == "s3":
                    gets_per_step.append((counted.counts["get"] - before) / steps)
                fetch[name].append(_fetch_batches_per_s(buffer, steps, batch))
    finally:
        for buffer in buffers.values():
            buffer.close()
    train_s3, train_local = statistics.median(steps_per_s["s3"]), statistics.median(steps_per_s["local"])
    fetch_s3, fetch_local = statistics.median(fetch["s3"]), statistics.median(fetch["local"])
    note = f"{DEFAULT_RECIPE.preset}, batch {batch}, {count} samples of 64², {steps} steps x {rounds} runs each"
    record(
        "training steps/s (S3, SeaweedFS)",
        train_s3,
        "steps/s",
        baseline="local folder",
        baseline_value=train_local,
        note=note,
    )
    record(
        "training batch fetch (S3, SeaweedFS)",
        fetch_s3,
        "batches/s",
        baseline="local folder",
        baseline_value=fetch_local,
        note=f"ReplayMixSource.next_batch alone, batch {batch}",
    )
    record(
        "object-store GETs per training step",
        statistics.mean(gets_per_step),
        "requests",
        baseline="samples per batch",
        baseline_value=batch,
        note=note,
    )
    ratio = train_s3 / train_local
    print(
        f"training   S3 {train_s3:6.2f} steps/s   local {train_local:6.2f} steps/s   ratio {ratio:.2f} "
        f"(target >= 0.9: {'ok' if ratio >= 0.9 else 'MISSED'})   ({note})"
    )
    print(
        f"batch fetch S3 {fetch_s3:6.1f} batches/s ({1000 / fetch_s3:.1f} ms)   local {fetch_local:6.1f} batches/s "
        f"({1000 / fetch_local:.1f} ms)   a step: {1000 / train_s3:.0f} ms on S3, {1000 / train_local:.0f} ms local "
        f"(the S3 fetch is {100 * train_s3 / fetch_s3:.1f}% of an S3 step)"
    )
    print(
        f"object-store requests per training step: {statistics.mean(gets_per_step):.1f} GETs (batch {batch}, "
        f"blob + x* where a sample has one); {dict(counted.counts)} in all, inserts included"
    )


def _load(urls: Sequence[str], body: bytes, per_client: int) -> float:
    """CLIENTS threads, client i posting to ``urls[i % len(urls)]``; returns samples per second in all."""
    return post_load(urls, body, per_client, clients=CLIENTS, n=SAMPLES_PER_REQUEST) * SAMPLES_PER_REQUEST


def _replicas(work: Path, quick: bool) -> None:
    buf = io.BytesIO()
    np.save(buf, _state(64))
    body = buf.getvalue()
    per_client, rounds = (2, 1) if quick else (8, 2)
    with ExitStack() as stack:
        url_a, _ = stack.enter_context(serve_process(work / "replica-a"))
        url_b, _ = stack.enter_context(serve_process(work / "replica-b"))
        _load([url_a, url_b], body, 1)  # warm both
        one: list[float] = []
        two: list[float] = []
        for _ in range(rounds):
            one.append(_load([url_a], body, per_client))
            two.append(_load([url_a, url_b], body, per_client))
    one_rate, two_rate = statistics.median(one), statistics.median(two)
    note = f"base model, {CLIENTS} clients, n = {SAMPLES_PER_REQUEST} per request, {per_client} requests each"
    record("sampling, 2 replicas", two_rate, "samples/s", baseline="1 replica", baseline_value=one_rate, note=note)
    record(
        "sampling per replica (2 replicas)",
        two_rate / 2,
        "samples/s",
        baseline="1 replica",
        baseline_value=one_rate,
        note=note,
    )
    print(
        f"sampling   1 replica {one_rate:6.1f} samples/s   2 replicas {two_rate:6.1f} samples/s "
        f"({two_rate / 2:.1f} per replica)   ratio {two_rate / one_rate:.2f} (report only: 2 cores)   ({note})"
    )


def main(quick: bool) -> None:
    work = Path(tempfile.mkdtemp(prefix="pwm-bench-scaleout-"))
    try:
        with start_seaweedfs(work / "seaweedfs") as server:
            bucket = open_store(f"s3://{server.bucket}/bench", local_root=work, **server.connection())
            _training(work, bucket, quick)
        _replicas(work, quick)
    finally:
        shutil.rmtree(work, ignore_errors=True)
