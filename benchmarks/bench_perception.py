"""Perception throughput: ingestion against KISS-ICP alone on the same decoded frames, real-time factor on a
10 Hz 32-beam simulated log, peak RSS of ingesting a long log, and BEV rasterisation against np.histogram2d.

Anchors are measured in the same run: KISS-ICP registering the already decoded frames (ingestion adds
reading, classification, accumulation and cropping on top: the ratio should stay at or above 0.7) and a plain
``np.histogram2d`` of the same points into the same grid.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from benchmarks._results import record
from perception.accumulate import frame_counts, world_cell_m
from perception.bev import ClassifiedPoints, rasterise
from perception.grid import GridSpec
from perception.ingest import IngestConfig, ingest_log
from perception.odometry import KissIcpOdometry
from perception.reader import open_log
from sim.log import SimConfig, simulate_log

HZ = 10.0


def _config(grid: GridSpec) -> IngestConfig:
    return IngestConfig(grid=grid, past_m=20.0, future_m=20.0, stride_m=2.0, icp_threads=1)


_CHILD = """
import json, sys
from perception.grid import GridSpec
from perception.ingest import IngestConfig, ingest_log
run = ingest_log(sys.argv[1], IngestConfig(grid=GridSpec(int(sys.argv[2]), 80.0), past_m=20.0, future_m=20.0,
                                           stride_m=2.0, icp_threads=1))
n = sum(1 for _ in run)
r = run.report
# VmHWM, not ru_maxrss: after fork + exec, ru_maxrss still counts the parent's memory at fork time (Linux).
hwm = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM:"))
print(json.dumps([hwm / 1024, n, r.frames_read, r.seconds,
                  r.peak_kept_frames, r.peak_kept_bytes]))
"""


def _peak_rss_ingest(path: Path, size: int) -> list[float]:
    """Peak RSS (MiB) of a fresh interpreter that imports only perception and ingests ``path``."""
    done = subprocess.run(
        [sys.executable, "-c", _CHILD, str(path), str(size)], check=True, capture_output=True, text=True
    )
    return list(json.loads(done.stdout.strip().splitlines()[-1]))


def bench_ingestion(quick: bool, folder: Path) -> None:
    duration = 6.0 if quick else 60.0
    path = folder / "drive.mcap"
    summary = simulate_log(path, SimConfig(seed=3, duration_s=duration, beams=32, hz=HZ))
    print(
        f"log: {summary.frames} frames, {summary.points_per_frame:.0f} points/frame, 32 beams, {HZ:.0f} Hz, "
        f"{summary.path_length_m:.0f} m, {summary.bytes / 2**20:.0f} MiB"
    )
    with open_log(path) as reader:
        frames = list(reader)
    odometry = KissIcpOdometry(max_range_m=100.0, min_range_m=2.0, max_threads=1)
    start = time.perf_counter()
    for frame in frames:
        odometry.pose(frame)
    kiss_s = time.perf_counter() - start
    kiss_fps = len(frames) / kiss_s
    for size in (128, 256) if not quick else (128,):
        run = ingest_log(path, _config(GridSpec(size, 80.0)))
        n = sum(1 for _ in run)
        fps = run.report.frames_per_s
        print(
            f"grid {size}: ingestion {fps:.1f} frames/s ({n} samples) | KISS-ICP alone {kiss_fps:.1f} frames/s "
            f"| ratio {fps / kiss_fps:.2f} (want >= 0.7) | {fps / HZ:.1f}x real time (want >= 2)"
        )
        record(
            f"ingestion, {size}-cell grid",
            fps,
            "frames/s",
            baseline="KISS-ICP alone on the same frames",
            baseline_value=kiss_fps,
            note=f"{summary.frames} frames, 32 beams, {HZ:g} Hz",
        )
    minutes = 0.5 if quick else 10.0
    long_path = folder / "long.mcap"
    simulate_log(long_path, SimConfig(seed=4, duration_s=60.0 * minutes, beams=32, columns=900, hz=HZ))
    rss, samples, frames_read, seconds, kept, kept_bytes = _peak_rss_ingest(long_path, 128)
    print(
        f"{minutes:g}-minute log ({frames_read:.0f} frames, {samples:.0f} samples, {seconds:.0f} s): peak RSS "
        f"{rss:.0f} MiB (want <= 2048 for 10 minutes); at most {kept:.0f} frames ({kept_bytes / 2**20:.0f} MiB "
        "of counts) held"
    )


def bench_rasterisation(quick: bool) -> None:
    rng = np.random.default_rng(0)
    n = 1_200_000 if quick else 6_000_000
    pts = np.stack([rng.uniform(-45, 45, n), rng.uniform(-45, 45, n), rng.uniform(-2, 2, n)], axis=1)
    classes = rng.integers(1, 4, n).astype(np.uint8)
    ground = rng.random(n) < 0.5
    intensity = rng.random(n).astype(np.float32)
    grid = GridSpec(256, 80.0)
    edges = np.linspace(-40, 40, 257)
    repeats = 3

    def best(fn: Callable[[], object]) -> float:
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            fn()
            times.append(time.perf_counter() - start)
        return min(times)

    anchor = best(lambda: np.histogram2d(pts[:, 0], pts[:, 1], bins=(edges, edges)))
    ours = best(lambda: rasterise(ClassifiedPoints(pts, classes, ground, intensity), grid))
    world = best(lambda: frame_counts(ClassifiedPoints(pts, classes, ground, intensity), world_cell_m(grid)))
    print(
        f"rasterise (8 count planes, 256 cells): {n / ours / 1e6:.1f} M points/s | np.histogram2d "
        f"{n / anchor / 1e6:.1f} M points/s | ratio {anchor / ours:.2f}"
    )
    print(f"world-frame sparse counts: {n / world / 1e6:.1f} M points/s | ratio to histogram2d {anchor / world:.2f}")
    record(
        "BEV rasterisation (8 count planes, 256 cells)",
        n / ours / 1e6,
        "M points/s",
        baseline="np.histogram2d of the same points",
        baseline_value=n / anchor / 1e6,
        note=f"{n:,} points",
    )


def main(quick: bool) -> None:
    bench_rasterisation(quick)
    with tempfile.TemporaryDirectory() as tmp:
        bench_ingestion(quick, Path(tmp))
