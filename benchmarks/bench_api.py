"""The API end to end against a direct model call, measured in the same run on the same model.

Figures: ``POST /v1/sample`` (N = 32, binary in and out) against ``WorldModel.sample`` (target ≤ 1.15×); JSON with
base64 against binary; 8 concurrent clients with and without request batching (throughput ratio), through HTTP
and against the sampling service alone; ``/healthz`` p99 latency while those clients keep the sampler busy
(target ≤ 20 ms). ``pwm serve`` runs in its own process on a free port; httpx clients run in threads here.
Timings alternate between the compared variants so a loaded machine slows all of them alike. Quick mode: the
``tiny`` preset; full: ``bev64-cpu``. Weights are one training step old: sampling cost does not depend on what
the weights learned.
"""

from __future__ import annotations

import asyncio
import json
import logging
import multiprocessing as mp
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from numpy.typing import NDArray

from api.npy import encode_b64_npy, encode_npy
from benchmarks._console import free_port, stop_pwm
from perception.grid import N_CHANNELS, UNSEEN_ROAD, Channel
from replay.db import make_engine, session_factory
from replay.migrate import upgrade
from service.registry import ModelRegistry
from service.serving import BatchingConfig, SamplingService, ServingConfig
from service.settings import load_settings
from service.wire_state import stacked_state

log = logging.getLogger(__name__)

N = 32
CLIENTS = 8


def _train(out_dir: Path, quick: bool) -> tuple[Path, str, str]:
    from worldmodel.presets import get_preset
    from worldmodel.sources import ArrayBatchSource
    from worldmodel.train import TrainConfig, train_world_model

    preset = "tiny" if quick else "bev64-cpu"
    arch = get_preset(preset).model_copy(update={"max_samples": max(64, get_preset(preset).max_samples)})
    size = arch.grid_size
    states = np.zeros((4, N_CHANNELS, size, size), dtype=np.float32)
    states[:, Channel.ROAD, :, size // 2 - 3 : size // 2 + 3] = 1.0
    states[:, Channel.OBSERVED] = 1.0
    config = TrainConfig(model=arch, steps=1, batch_size=2, warmup_steps=1, device="cpu", checkpoint_every=0)
    result = train_world_model(ArrayBatchSource(states, states), config, out_dir)
    assert result.checkpoint is not None and result.version is not None
    return result.checkpoint, result.version, preset


def _state(size: int) -> NDArray[np.float32]:
    """(road, intensity, observed): the lower half seen, a road running through it; the upper half unseen."""
    state = np.zeros((3, size, size), dtype=np.float32)
    state[0] = UNSEEN_ROAD
    state[0, size // 2 :] = 0.0
    state[0, size // 2 :, size // 2 - 3 : size // 2 + 3] = 1.0
    state[2, size // 2 :] = 1.0
    return state


@contextmanager
def _server(data_dir: Path, **api: str) -> Iterator[str]:
    """``pwm serve`` in its own process (clients here never share its GIL), ready once a model is loaded."""
    with serve_process(data_dir, api) as (url, _):
        yield url


@contextmanager
def serve_process(
    data_dir: Path, api: Mapping[str, str] | None = None, extra_env: Mapping[str, str] | None = None
) -> Iterator[tuple[str, int]]:
    """``pwm serve`` with ``api`` settings (``PWM_API__*``) and ``extra_env`` in its own process; yields its URL and
    pid once a model is loaded, and stops it (SIGINT, then kill) afterwards. Also the harness of
    ``tests/api/test_body_limits_rss.py``."""
    port = free_port()
    settings = {f"PWM_API__{key.upper()}": value for key, value in (api or {}).items()}
    env = {**os.environ, **(extra_env or {}), **settings}
    command = [sys.executable, "-c", "from cli import entry_point; entry_point()"]
    command += ["--data-dir", str(data_dir), "--log-level", "WARNING", "serve", "--port", str(port)]
    proc = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"pwm serve exited: {proc.stderr.read().decode()[-2000:] if proc.stderr else ''}")
            try:
                if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("pwm serve did not become ready")
            time.sleep(0.1)
        yield url, proc.pid
    finally:
        stop_pwm(proc, signal.SIGINT)


def _interleaved_ms(calls: dict[str, Callable[[], object]], reps: int) -> dict[str, float]:
    """Median milliseconds of each call, alternating between them so all see the same machine load."""
    for call in calls.values():
        call()  # warm-up
    times: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(reps):
        for name, call in calls.items():
            started = time.perf_counter()
            call()
            times[name].append((time.perf_counter() - started) * 1000.0)
    return {name: statistics.median(values) for name, values in times.items()}


def _probe(url: str, ready: Any, stop: Any, out: Any) -> None:
    """/healthz latencies (ms) until ``stop`` is set; ``ready`` once the first probe answered. Runs in a process
    of its own: a prober thread beside the eight client threads would mostly measure the benchmark's own GIL, not
    the server."""
    latencies: list[float] = []
    with httpx.Client(base_url=url, timeout=30) as http:
        http.get("/healthz").raise_for_status()  # connected and warm: the load may start
        ready.set()
        while not stop.is_set():
            started = time.perf_counter()
            http.get("/healthz").raise_for_status()
            latencies.append((time.perf_counter() - started) * 1000.0)
            time.sleep(0.005)
    out.put(latencies)


def post_load(
    urls: Sequence[str],
    body: bytes,
    per_client: int,
    clients: int = CLIENTS,
    n: int = 4,
    health: list[float] | None = None,
) -> float:
    """``clients`` threads, client i posting ``per_client`` requests of ``n`` samples to ``urls[i % len(urls)]``;
    returns requests per second in all. With ``health``, a separate process probes /healthz of ``urls[0]`` all
    along and its latencies (ms) are appended."""
    errors: list[str] = []

    def client(url: str) -> None:
        with httpx.Client(base_url=url, timeout=120) as http:
            for _ in range(per_client):
                answer = http.post(
                    "/v1/sample",
                    params={"n": n},
                    content=body,
                    headers={"Content-Type": "application/x-npy", "Accept": "application/x-npy"},
                )
                if answer.status_code != 200:
                    errors.append(answer.text[:200])

    ctx = mp.get_context("spawn")
    ready, stop, out = ctx.Event(), ctx.Event(), ctx.Queue()
    workers = [threading.Thread(target=client, args=(urls[i % len(urls)],)) for i in range(clients)]
    probe = ctx.Process(target=_probe, args=(urls[0], ready, stop, out)) if health is not None else None
    if probe is not None:
        probe.start()
        # A spawned interpreter imports this module (and torch) first: on a busy box that took longer than the
        # whole load, which then ran unprobed ("0 probes").
        if not ready.wait(timeout=120):
            raise RuntimeError("the /healthz prober did not start")
    started = time.perf_counter()
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join()
    elapsed = time.perf_counter() - started
    stop.set()
    if probe is not None and health is not None:
        health.extend(out.get(timeout=60))
        probe.join()
    if errors:
        raise RuntimeError(f"{len(errors)} failed requests under load: {errors[0]}")
    return clients * per_client / elapsed


def _service_rps(registry: ModelRegistry, state: NDArray[np.float32], batching: bool, per_client: int) -> float:
    """The sampling service alone (no HTTP): CLIENTS concurrent callers, requests of n = 4 per second."""

    async def run() -> float:
        service = SamplingService(registry, config=ServingConfig(batching=BatchingConfig(merge=batching)))
        await service.start(watch=False)
        try:

            async def caller() -> None:
                for i in range(per_client):
                    await service.sample(state, 4, seed=i)

            await asyncio.gather(*(caller() for _ in range(CLIENTS)))  # warm-up
            started = time.perf_counter()
            await asyncio.gather(*(caller() for _ in range(CLIENTS)))
            return CLIENTS * per_client / (time.perf_counter() - started)
        finally:
            await service.stop()

    return asyncio.run(run())


def main(quick: bool) -> None:
    from worldmodel.model import WorldModel

    reps, per_client, rounds = (5, 3, 4) if quick else (20, 8, 6)
    with tempfile.TemporaryDirectory(prefix="pwm-bench-api-") as tmp:
        root = Path(tmp)
        checkpoint, version, preset = _train(root / "model", quick)
        settings = load_settings(data_dir=root / "var", api={"max_samples_per_request": 64})
        engine = make_engine(settings.resolved_database_url)
        upgrade(engine)
        registry = ModelRegistry(session_factory(engine))
        registry.register("world-model", version, checkpoint, preset)
        model = WorldModel.load(checkpoint, device="cpu")
        service_state = stacked_state(_state(model.grid_size))
        service_on, service_off = [], []
        for _ in range(rounds):
            service_on.append(_service_rps(registry, service_state, True, per_client))
            service_off.append(_service_rps(registry, service_state, False, per_client))
        engine.dispose()

        state = _state(model.grid_size)
        full_state = np.zeros((N_CHANNELS, model.grid_size, model.grid_size), dtype=np.float32)
        full_state[:3] = state
        npy_body = encode_npy(state.astype(np.float16))
        json_body = json.dumps({"state": encode_b64_npy(state.astype(np.float16)), "n": N, "seed": 1}).encode()
        npy_headers = {"Content-Type": "application/x-npy", "Accept": "application/x-npy"}

        # Two servers side by side; a batch cap of one sample is batching off (every request its own pass).
        # Load rounds alternate between them so both see the same machine load.
        with (
            _server(root / "var", max_samples_per_request="64") as url,
            _server(root / "var", max_samples_per_request="64", max_batch_size="1") as unbatched_url,
            httpx.Client(base_url=url, timeout=120) as http,
        ):
            timings = _interleaved_ms(
                {
                    "direct": lambda: model.sample(full_state, N, seed=1),
                    "binary": lambda: http.post(
                        "/v1/sample", params={"n": N, "seed": 1}, content=npy_body, headers=npy_headers
                    ).raise_for_status(),
                    "json": lambda: http.post(
                        "/v1/sample", content=json_body, headers={"Content-Type": "application/json"}
                    ).raise_for_status(),
                },
                reps,
            )
            health: list[float] = []
            batched, unbatched = [], []
            for round_index in range(rounds):
                # Which server goes first alternates too: neither always meets the other's leftovers.
                if round_index % 2 == 0:
                    batched.append(post_load([url], npy_body, per_client, health=health))
                    unbatched.append(post_load([unbatched_url], npy_body, per_client))
                else:
                    unbatched.append(post_load([unbatched_url], npy_body, per_client))
                    batched.append(post_load([url], npy_body, per_client, health=health))
            batched_rps, unbatched_rps = statistics.median(batched), statistics.median(unbatched)
    direct_ms, binary_ms, json_ms = timings["direct"], timings["binary"], timings["json"]

    p99 = float(np.percentile(health, 99)) if health else float("nan")
    print(
        f"preset {preset}, grid {model.grid_size}, N = {N}, {reps} reps; load: {rounds} rounds of "
        f"{CLIENTS} clients x {per_client} requests of n = 4"
    )
    print(f"direct WorldModel.sample     {direct_ms:8.1f} ms  (anchor)")
    print(f"POST /v1/sample binary       {binary_ms:8.1f} ms  ratio {binary_ms / direct_ms:5.2f}x  (target <= 1.15x)")
    print(f"POST /v1/sample JSON-base64  {json_ms:8.1f} ms  ratio {json_ms / binary_ms:5.2f}x of binary")
    print(f"8 clients, batching on       {batched_rps:8.1f} req/s")
    print(f"8 clients, batching off      {unbatched_rps:8.1f} req/s  batching gain {batched_rps / unbatched_rps:5.2f}x")
    on, off = statistics.median(service_on), statistics.median(service_off)
    print(f"service alone, batching on   {on:8.1f} req/s")
    print(f"service alone, batching off  {off:8.1f} req/s  batching gain {on / off:5.2f}x (no HTTP)")
    print(f"/healthz under load          p99 {p99:6.1f} ms over {len(health)} probes  (target <= 20 ms)")
