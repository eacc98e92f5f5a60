"""Replay buffer throughput with its blobs in a SeaweedFS bucket against the local blob folder, in one run.

Figures: insert samples/s (batches of 16, every blob durable before its row commits) and read samples/s (uniform
batches of 32, each blob fetched and sha256-checked), both on SQLite, 256² samples (~180 KB of blobs each). The
baseline is the same buffer with its blobs in a local folder (fsynced). Target (issue 30): S3 at least 0.5x local.
SeaweedFS runs on this machine, so the bucket costs round trips and the server's CPU, not a network.

The two buffers take turns batch by batch (``_measure``), so a drift of the shared box's load hits both alike.

Measured 2026-12-25 on the 2-core box under a load average of 10-16 (other test runs). Before: the stores one after
the other and a thread pool started per read batch: read 0.35-0.69x over four runs, 0.46x and (with the pool kept,
``replay.parallel.shared_pool``) 0.55x and 0.32x in three more, so the order of the runs decided as much as the code.
Interleaved, with the pool kept: insert 0.66x and 0.71x, read 0.53x and 0.74x over two runs.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np

from benchmarks._results import record
from benchmarks._setup import road_sample
from perception.sample import BevSample
from replay.buffer import BufferConfig, ReplayBuffer
from storage import ObjectStore, open_store
from storage.seaweedfs import start_seaweedfs


def _measure(
    work: Path, stores: dict[str, Path | ObjectStore], samples: list[BevSample], batches: int
) -> dict[str, tuple[float, float]]:
    """(insert, read) samples/s per store. The stores take turns, batch by batch, in both phases (the loaded box's
    speed drifts within seconds: measured one after the other, the ratio swung 0.32-0.69x between runs)."""
    elapsed = {name: [0.0, 0.0] for name in stores}
    with ExitStack() as stack:
        buffers = {}
        for name, blobs in stores.items():
            (work / name).mkdir(exist_ok=True)
            buf = stack.enter_context(
                ReplayBuffer(f"sqlite:///{work / name / 'bench.db'}", blobs, BufferConfig(val_fraction=0.0))
            )
            buffers[name] = (buf, buf.register_log("b" * 64, "bench.mcap", 1).id)
        for i in range(0, len(samples), 16):
            for name, (buf, log_id) in buffers.items():
                start = time.perf_counter()
                buf.add(log_id, samples[i : i + 16])
                elapsed[name][0] += time.perf_counter() - start
        rngs = {name: np.random.default_rng(0) for name in buffers}
        for name, (buf, _) in buffers.items():
            buf.sample(32, "uniform", rng=rngs[name])  # warm the caches once
        for _ in range(batches):
            for name, (buf, _) in buffers.items():
                start = time.perf_counter()
                buf.sample(32, "uniform", rng=rngs[name])
                elapsed[name][1] += time.perf_counter() - start
    return {name: (len(samples) / e[0], batches * 32 / e[1]) for name, e in elapsed.items()}


def main(quick: bool) -> None:
    samples = [road_sample(i) for i in range(64 if quick else 320)]
    batches = 5 if quick else 30
    work = Path(tempfile.mkdtemp(prefix="pwm-bench-storage-"))
    try:
        with start_seaweedfs(work / "seaweedfs") as server:
            bucket = open_store(f"s3://{server.bucket}/bench", local_root=work, **server.connection())
            rates = _measure(work, {"local": work / "local" / "blobs", "s3": bucket.child("blobs")}, samples, batches)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    local, s3 = rates["local"], rates["s3"]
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
