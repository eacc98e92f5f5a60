"""Training beside serving and ingestion on a shared CPU: training steps/s alone against while ``pwm serve``
answers a stream of ``POST /v1/sample`` and an ingestion runs (target: at least 70 % of alone).

Each arm is separate processes started the way pwm starts them: the trainer (``bev64-cpu``, the service's batch
size) and the ingestion loop get the environment of ``service.threads.openmp_env`` with their thread budgets
from the settings; the API server gets the wait policy and its sampling-thread budget. The third arm repeats the
loaded run with the same budgets but OpenMP's default waits (spin in the barrier, then sleep).
Also printed: the sample stream's requests/s and median latency in both loaded arms (is the server responsive?).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np

from api.npy import encode_npy
from benchmarks.bench_api import _server, _state
from service.runtime import open_runtime
from service.settings import ThreadSettings, load_settings
from service.threads import PASSIVE_OPENMP, child_environment, openmp_env

PRESET = "bev64-cpu"
BATCH = 8

_TRAINER = f"""
import json, sys
import numpy as np
from perception.grid import N_CHANNELS, Channel
from worldmodel.sources import ArrayBatchSource
from worldmodel.train import TrainConfig, train_world_model
seconds, out, threads = float(sys.argv[1]), sys.argv[2], sys.argv[3]
rng = np.random.default_rng(0)
states = np.zeros((16, N_CHANNELS, 64, 64), dtype=np.float32)
states[:, Channel.ROAD] = rng.random((16, 64, 64)) > 0.7
states[:, Channel.OBSERVED] = 1.0
config = TrainConfig(preset="{PRESET}", steps=100000, batch_size={BATCH}, warmup_steps=1, device="cpu",
                     checkpoint_every=0, log_every=1, num_threads=int(threads) if threads != "none" else None)
class Done(Exception):
    pass
rate = []
def on_progress(p):
    # A time window, not a step count: a collapsed arm would otherwise take minutes per step.
    if p.elapsed_s >= seconds and p.step >= 2:
        rate.append(p.steps_per_s)
        raise Done
try:
    train_world_model(ArrayBatchSource(states, states), config, out, on_progress=on_progress)
except Done:
    pass
print(json.dumps({{"steps_per_s": rate[0]}}))
"""

_INGEST_LOOP = """
import sys, time
from perception.ingest import IngestConfig, ingest_log
from perception.grid import GridSpec
path, threads, until = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
config = IngestConfig(grid=GridSpec(64, 80.0), past_m=10.0, future_m=10.0, stride_m=2.0, icp_threads=threads)
while time.time() < until:
    with ingest_log(path, config) as run:
        for _ in run:
            pass
"""


def _env(extra: dict[str, str], spin: bool) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in PASSIVE_OPENMP and k not in ("OMP_NUM_THREADS",)}
    env.update(extra)
    if spin:  # the runtime's own default: spin a while in the barrier, then sleep
        for key in PASSIVE_OPENMP:
            env.pop(key, None)
    return env


def _train(root: Path, seconds: float, threads: ThreadSettings, spin: bool) -> float:
    extra = openmp_env(threads.model_copy(update={"passive_wait": not spin}), threads.worker)
    budget = "none" if threads.worker is None else str(threads.worker)
    out = subprocess.run(
        [sys.executable, "-c", _TRAINER, str(seconds), str(root / f"run-{time.monotonic_ns()}"), budget],
        env=_env(extra, spin),
        capture_output=True,
        text=True,
        check=True,
    )
    return float(json.loads(out.stdout.strip().splitlines()[-1])["steps_per_s"])


@contextmanager
def _ingesting(log: Path, threads: ThreadSettings, spin: bool, seconds: float) -> Iterator[None]:
    icp = 0 if threads.ingestion is None else threads.ingestion
    extra = openmp_env(threads.model_copy(update={"passive_wait": not spin}), threads.ingestion)
    until = str(time.time() + seconds)
    proc = subprocess.Popen(
        [sys.executable, "-c", _INGEST_LOOP, str(log), str(icp), until],
        env=_env(extra, spin),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        yield
    finally:
        proc.terminate()
        proc.wait(timeout=30)


class _SampleStream(threading.Thread):
    """One client posting ``POST /v1/sample?n=8`` back to back; records each latency."""

    def __init__(self, url: str, body: bytes) -> None:
        super().__init__(daemon=True)
        self.url, self.body = url, body
        self.latencies: list[float] = []
        self.stop = threading.Event()

    def run(self) -> None:
        headers = {"Content-Type": "application/x-npy", "Accept": "application/x-npy"}
        with httpx.Client(base_url=self.url, timeout=120) as http:
            while not self.stop.is_set():
                started = time.perf_counter()
                http.post("/v1/sample", params={"n": 8, "seed": 1}, content=self.body, headers=headers)
                self.latencies.append(time.perf_counter() - started)


@contextmanager
def _serving(data: Path, threads: ThreadSettings, spin: bool) -> Iterator[str]:
    """``pwm serve`` with the settings' API budget; ``spin`` turns the passive wait policy off for it."""
    # pwm serve sets the OpenMP wait variables itself unless told not to.
    env: dict[str, str | None] = dict.fromkeys(PASSIVE_OPENMP)
    env["PWM_THREADS__PASSIVE_WAIT"] = "false" if spin else "true"
    with child_environment(env), _server(data) as url:
        yield url


def _loaded(root: Path, data: Path, log: Path, seconds: float, threads: ThreadSettings, spin: bool) -> dict[str, float]:
    with _serving(data, threads, spin) as url:
        stream = _SampleStream(url, encode_npy(_state(64).astype(np.float16)))
        stream.start()
        try:
            with _ingesting(log, threads, spin, seconds=3600):
                time.sleep(2.0)  # both loads running before the trainer starts
                rate = _train(root, seconds, threads, spin)
        finally:
            stream.stop.set()
            stream.join(timeout=120)
    lat = stream.latencies
    return {
        "steps_per_s": rate,
        "requests_per_s": len(lat) / sum(lat) if lat else 0.0,
        "p50_ms": 1000 * statistics.median(lat) if lat else float("nan"),
    }


def _model(root: Path, data: Path) -> None:
    """A registered one-step ``bev64-cpu`` model: sampling cost does not depend on what the weights learned."""
    from benchmarks.bench_api import _train as train_once

    checkpoint, version, _ = train_once(root / "model", quick=False)
    with open_runtime(load_settings(data_dir=data), with_buffer=False) as rt:
        rt.registry.register("world-model", version, checkpoint, PRESET)


def main(quick: bool) -> None:
    from sim.log import SimConfig, simulate_log

    seconds, repeats = (20.0, 1) if quick else (90.0, 2)
    threads = load_settings().threads
    print(
        f"thread budgets: api {threads.api}, worker {threads.worker}, ingestion {threads.ingestion}; "
        f"passive OpenMP waits {threads.passive_wait}; {os.cpu_count()} CPUs; {PRESET} batch {BATCH}"
    )
    with tempfile.TemporaryDirectory(prefix="pwm-bench-contention-") as tmp:
        root = Path(tmp)
        data = root / "var"
        _model(root, data)
        log = root / "drive.mcap"
        simulate_log(log, SimConfig(seed=0, world="suburban", duration_s=10.0 if quick else 20.0, beams=32))
        _train(root, 1.0, threads, spin=False)  # warm the file cache and torch's import
        alone, loaded, spinning = [], [], []
        for _ in range(repeats):  # arms alternate, so a noisy machine slows each alike
            alone.append(_train(root, seconds, threads, spin=False))
            loaded.append(_loaded(root, data, log, seconds, threads, spin=False))
            spinning.append(_loaded(root, data, log, seconds, threads, spin=True))
    a = statistics.median(alone)
    b = statistics.median(r["steps_per_s"] for r in loaded)
    c = statistics.median(r["steps_per_s"] for r in spinning)
    print(f"training alone               {a:6.3f} steps/s")
    print(f"beside serving + ingestion   {b:6.3f} steps/s = {b / a:5.1%} of alone (target >= 70%)")
    print(f"  same with spinning waits       {c:6.3f} steps/s = {c / a:5.1%} of alone")
    for name, runs in (("budgets", loaded), ("spinning", spinning)):
        rps = statistics.median(r["requests_per_s"] for r in runs)
        p50 = statistics.median(r["p50_ms"] for r in runs)
        print(f"sample stream ({name}): {rps:5.2f} requests/s, median {p50:6.0f} ms (n=8)")
