"""Replay buffer throughput with its blobs in a SeaweedFS bucket against the local blob folder, in one run.

Figures: insert samples/s (batches of 16, every blob durable before its row commits) and read samples/s (uniform
batches of 32, each blob fetched and sha256-checked), both on SQLite, 256² samples (~180 KB of blobs each). The
baseline is the same buffer with its blobs in a local folder (fsynced). Target (issue 30): S3 at least 0.5x local.
SeaweedFS runs on this machine, so the bucket costs round trips and the server's CPU, not a network.

Measured 2026-12-25 on the 2-core box under a load average of 10-12 (other test runs): insert 40.9-43.5 samples/s
on S3 against 53.5-94.7 local (0.44-0.81x), read 81.8-121.1 against 154.1-269.8 (0.35-0.69x), over four runs. The
S3 path spends more CPU per sample (the server's and HTTP), so it loses more to a shared box; re-measure quiet.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks._results import record
from benchmarks.bench_replay import bev_sample
from perception.sample import BevSample
from replay.buffer import ReplayBuffer
from storage import ObjectStore, open_store
from storage.seaweedfs import start_seaweedfs


def _measure(folder: Path, blobs: Path | ObjectStore, samples: list[BevSample], batches: int) -> tuple[float, float]:
    with ReplayBuffer(f"sqlite:///{folder / 'bench.db'}", blobs, val_fraction=0.0) as buf:
        log = buf.register_log("b" * 64, "bench.mcap", 1)
        start = time.perf_counter()
        for i in range(0, len(samples), 16):
            buf.add(log.id, samples[i : i + 16])
        insert = len(samples) / (time.perf_counter() - start)
        rng = np.random.default_rng(0)
        buf.sample(32, "uniform", rng=rng)  # warm the caches once
        start = time.perf_counter()
        for _ in range(batches):
            buf.sample(32, "uniform", rng=rng)
        read = batches * 32 / (time.perf_counter() - start)
    return insert, read


def main(quick: bool) -> None:
    samples = [bev_sample(i) for i in range(64 if quick else 320)]
    batches = 5 if quick else 30
    work = Path(tempfile.mkdtemp(prefix="pwm-bench-storage-"))
    try:
        (work / "local").mkdir()
        local = _measure(work / "local", work / "local" / "blobs", samples, batches)
        with start_seaweedfs(work / "seaweedfs") as server:
            bucket = open_store(f"s3://{server.bucket}/bench", local_root=work, **server.connection())
            (work / "s3").mkdir()
            s3 = _measure(work / "s3", bucket.child("blobs"), samples, batches)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    for what, unit_note, s3_val, local_val in (
        ("insert", "batches of 16", s3[0], local[0]),
        ("read", "uniform batches of 32", s3[1], local[1]),
    ):
        note = f"{len(samples)} samples of 256², SQLite, {unit_note}"
        record(
            f"replay {what} (S3, SeaweedFS)",
            s3_val,
            "samples/s",
            baseline="local folder",
            baseline_value=local_val,
            note=note,
        )
        ratio = s3_val / local_val
        print(
            f"replay {what:<6} S3 {s3_val:8.1f} samples/s   local folder {local_val:8.1f} samples/s   "
            f"ratio {ratio:.2f} (target >= 0.5: {'ok' if ratio >= 0.5 else 'MISSED'})   ({note})"
        )
