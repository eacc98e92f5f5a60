"""Memory per hot swap and per continual round, with and without handing freed heap back (issue 31's soak, in
minutes): what the soak repeats, repeated here alone, with RSS read at the same phase (idle) after each repetition.

Two parts, each arm in a fresh process of its own (spawned, so the arms share no heap):

* serving: the API's ``SamplingService`` (its watcher polling every ``POLL_S``) over a SQLite registry of tiny
  versions, each a fresh copy of one of two trained checkpoints, so every swap loads (and on ONNX Runtime exports) a
  version it has never seen, as a continual round's promotion does. A client samples at ``RATE_HZ`` until the swap
  and ``SAMPLE_S`` after it; RSS is read ``IDLE_S`` after the client paused.
* a worker: ``build_worker`` over the small loop preset (``service.settings_small``: SQLite, local folders), one
  simulated drive queued per round and run until idle (ingestion, pseudo ground truth, fine-tune, evaluation and
  promotion); RSS read ``IDLE_S`` after the round.

Arms: ``baseline`` (``release_memory`` off: the allocator keeps what was freed, malloc's default arenas), ``release``
(what pwm does: ``malloc_trim(0)`` after each swap and job, at most ``service.memory.ARENA_MAX`` arenas); the full
run adds ``trim only`` for the worker (the trim, with glibc's default arenas). Figures: the growth per swap / round
(Theil–Sen slope of RSS over the repetitions after the first ``WARM``), the level after the last, and each against
the baseline arm of the same run. A per-swap growth g at one promotion per round of length r is g * 3600 / r MB/h:
the soak's target is 5 MB/h.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import statistics
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks._results import REPO, record
from benchmarks._slopes import theil_sen_slope
from worldmodel.inference import Backend

WARM = 2  # repetitions left out of the slope: the first swaps and rounds fill caches and pools once
POLL_S = 0.2  # the serving watcher's poll (api.model_poll_s)
RATE_HZ = 5.0  # the client's sampling rate
SAMPLE_S = 1.5  # sampling after a swap, on the new model
IDLE_S = 1.0  # the client paused (or the round over) before RSS is read
DRIVE_CACHE = REPO / "var" / "bench-memory" / "drives"
DRIVE_S = 8.0  # simulated seconds per drive: a round's new samples


@dataclass(frozen=True)
class Arm:
    name: str
    release: bool
    environment: dict[str, str]  # set before the arm's process starts (glibc reads it then)


BASELINE = Arm("baseline", release=False, environment={})
RELEASE = Arm("release", release=True, environment={})
# glibc's own default (8 arenas per core) stated explicitly: service.memory leaves an explicit setting alone.
TRIM_ONLY = Arm("trim only", release=True, environment={"MALLOC_ARENA_MAX": str(8 * (os.cpu_count() or 1))})


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


# -- set-up (in this process: its memory is not measured) ----------------------------------------------------------


def tiny_checkpoints(folder: Path) -> list[Path]:
    """Two tiny world models trained two steps each on simulated road states (their weights differ)."""
    from benchmarks._setup import road_sample
    from worldmodel.sources import ArrayBatchSource
    from worldmodel.train import TrainConfig, train_world_model

    out: list[Path] = []
    for seed in (0, 1):
        samples = [road_sample(seed * 100 + i, 64) for i in range(8)]
        past = np.stack([s.x_past for s in samples])
        full = np.stack([s.x_full for s in samples])
        config = TrainConfig(
            preset="tiny", steps=2, batch_size=2, warmup_steps=1, seed=seed, device="cpu", checkpoint_every=0
        )
        result = train_world_model(ArrayBatchSource(past, full, seed=seed), config, folder / f"model-{seed}")
        assert result.checkpoint is not None
        out.append(Path(result.checkpoint))
    return out


def simulated_drives(count: int) -> list[Path]:
    """``count`` short simulated drives (seeds 2000, 2001, ...), made once into ``DRIVE_CACHE``."""
    from sim.log import SimConfig, simulate_log

    DRIVE_CACHE.mkdir(parents=True, exist_ok=True)
    drives: list[Path] = []
    for seed in range(2000, 2000 + count):
        path = DRIVE_CACHE / f"drive-{seed}-{DRIVE_S:g}s.mcap"
        if not path.is_file():
            partial = path.with_suffix(".partial")
            config = SimConfig(
                seed=seed, world="grid", duration_s=DRIVE_S, beams=16, columns=720, moving_cars=4, size_m=300.0
            )
            simulate_log(partial, config)
            partial.rename(path)
        drives.append(path)
    return drives


# -- the arms (each in a process of its own) -------------------------------------------------------------------


def serving_arm(root: Path, checkpoints: list[Path], swaps: int, backend: Backend, release: bool) -> list[float]:
    """RSS (MB) once idle after the first load and after each of ``swaps`` hot swaps."""
    import torch

    from benchmarks.bench_api import _state
    from replay.db import make_engine, session_factory
    from replay.schema import Base
    from service.model_loading import backend_loader
    from service.registry import ModelRegistry
    from service.serving import SamplingService, ServingConfig
    from service.wire_state import stacked_state
    from worldmodel.inference import InferenceConfig

    torch.set_num_threads(1)
    root.mkdir(parents=True)
    engine = make_engine(f"sqlite:///{root / 'registry.db'}")
    Base.metadata.create_all(engine)
    registry = ModelRegistry(session_factory(engine))
    for i in range(swaps + 1):
        folder = shutil.copytree(checkpoints[i % len(checkpoints)], root / f"v{i}")
        registry.register("world-model", f"v{i}", folder, "tiny", auto_promote=False)
    registry.promote("v0")
    loader = backend_loader(InferenceConfig(backend=backend, num_threads=1))
    config = ServingConfig(poll_s=POLL_S, release_memory=release)
    state = stacked_state(_state(64))

    async def run() -> list[float]:
        service = SamplingService(registry, loader, config)
        await service.start()
        levels: list[float] = []
        try:

            async def sample_until(version: str, after_s: float) -> None:
                """Sample at RATE_HZ until ``version`` serves, then ``after_s`` more on it."""
                seed, until = 0, float("inf")
                while time.monotonic() < until:
                    await service.sample(state, 2, seed=seed)
                    seed += 1
                    if until == float("inf") and service.model_version == version:
                        until = time.monotonic() + after_s
                    await asyncio.sleep(1 / RATE_HZ)

            await asyncio.sleep(IDLE_S)
            levels.append(rss_mb())
            for i in range(1, swaps + 1):
                await asyncio.to_thread(registry.promote, f"v{i}")
                await sample_until(f"v{i}", SAMPLE_S)
                await asyncio.sleep(IDLE_S)
                levels.append(rss_mb())
        finally:
            await service.stop()
        return levels

    return asyncio.run(run())


def worker_arm(root: Path, drives: list[Path], release: bool) -> tuple[list[float], list[float]]:
    """RSS (MB) once idle after each round, and each round's seconds: ``drives[0]`` is the validation drive, each
    later one a round's new data."""
    from service.assembly import build_worker
    from service.embedded import queue_local_log
    from service.settings import load_settings
    from service.settings_small import small_loop_sections

    sections = small_loop_sections(where_next={"enabled": False}, base_models={"enabled": False})
    settings = load_settings(data_dir=root, database_url=f"sqlite:///{root / 'pwm.db'}", **sections)
    worker, runtime = build_worker(settings, name="bench-memory")
    worker.release_memory = release
    levels: list[float] = []
    seconds: list[float] = []
    try:
        queue_local_log(runtime, drives[0], split="val")
        for drive in drives[1:]:
            started = time.monotonic()
            queue_local_log(runtime, drive, split="train")
            worker.run(until_idle=True)
            seconds.append(time.monotonic() - started)
            time.sleep(IDLE_S)
            levels.append(rss_mb())
    finally:
        runtime.close()
    return levels, seconds


def in_process(arm: Arm, fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)`` in a fresh spawned process started with ``arm``'s environment."""
    saved = {key: os.environ.get(key) for key in arm.environment}
    os.environ.update(arm.environment)
    try:
        with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
            return pool.submit(fn, *args).result()
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


# -- figures -----------------------------------------------------------------------------------------------------


def growth(levels: list[float]) -> float:
    """MB per repetition after the first ``WARM`` (Theil–Sen)."""
    kept = levels[WARM:]
    return theil_sen_slope(range(len(kept)), kept)


def _report(what: str, unit: str, results: dict[str, list[float]]) -> None:
    base = results[BASELINE.name]
    for arm, levels in results.items():
        print(f"{what} {arm}: RSS {' '.join(f'{v:.0f}' for v in levels)} MB", flush=True)
        print(f"  {growth(levels):+.2f} MB per {unit} after {WARM} (baseline {growth(base):+.2f})", flush=True)
        print(f"  level after the last {unit}: {levels[-1]:.0f} MB (baseline {base[-1]:.0f})", flush=True)
        if arm == BASELINE.name:
            continue
        record(
            f"memory {what} {arm} growth per {unit}",
            growth(levels),
            "MB",
            baseline="baseline arm",
            baseline_value=growth(base),
            note=f"Theil-Sen over {len(levels) - WARM} {unit}s after {WARM}",
        )
        record(
            f"memory {what} {arm} RSS after the last {unit}",
            levels[-1],
            "MB",
            baseline="baseline arm",
            baseline_value=base[-1],
        )


def main(quick: bool = False) -> None:
    swaps = 8 if quick else 20
    rounds = 6 if quick else 12
    backends = ["onnxruntime"] if quick else ["onnxruntime", "pytorch"]  # ONNX Runtime: the default backend
    worker_arms = [BASELINE, RELEASE] if quick else [BASELINE, TRIM_ONLY, RELEASE]
    print(f"load: {os.getloadavg()[0]:.1f} (1 min) on {os.cpu_count()} cores", flush=True)
    with tempfile.TemporaryDirectory(prefix="pwm-bench-memory-") as tmp:
        root = Path(tmp)
        checkpoints = tiny_checkpoints(root / "models")
        drives = simulated_drives(rounds + 1)
        for backend in backends:
            results: dict[str, list[float]] = {}
            for arm in (BASELINE, RELEASE):
                folder = root / f"serving-{backend}-{arm.name.replace(' ', '-')}"
                results[arm.name] = in_process(arm, serving_arm, folder, checkpoints, swaps, backend, arm.release)
            _report(f"serving ({backend})", "swap", results)
        levels: dict[str, list[float]] = {}
        seconds: dict[str, list[float]] = {}
        for arm in worker_arms:
            folder = root / f"worker-{arm.name.replace(' ', '-')}"
            levels[arm.name], seconds[arm.name] = in_process(arm, worker_arm, folder, drives, arm.release)
        _report("worker", "round", levels)
        for arm, times in seconds.items():
            median = statistics.median(times[WARM:])
            print(f"worker {arm}: a round takes {median:.1f} s (median)", flush=True)
            if arm != BASELINE.name:
                base = statistics.median(seconds[BASELINE.name][WARM:])
                record(f"memory worker {arm} round time", median, "s", baseline="baseline arm", baseline_value=base)
    print(f"load: {os.getloadavg()[0]:.1f} (1 min) at the end", flush=True)


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_memory", description=__doc__)
    parser.add_argument("--quick", action="store_true")
    main(quick=parser.parse_args().quick)
