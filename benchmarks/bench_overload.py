"""Overload: how ``pwm serve`` holds up when more sampling work arrives than it can do (issue 17).

Figures, against one ``pwm serve`` process on 127.0.0.1 with a bounded queue: throughput at capacity (closed-loop
clients); for a burst of simultaneous ``POST /v1/sample`` requests, the share answered 200, 503 (queue full) and
504 (deadline), and client time-outs (target: none); the server's peak RSS against its idle RSS; the time of one
request after the burst against the same request idle (target <= 2x); ``/healthz`` p50/p99 during the burst.
Bounded in count and time: quick mode bursts 40 requests, full mode 200; the client time-out is the server's
deadline plus a margin, so a burst ends within about a minute whatever happens.
"""

from __future__ import annotations

import asyncio
import multiprocessing as mp
import statistics
import tempfile
import time
from collections import Counter
from pathlib import Path

import httpx
import numpy as np

from api.npy import encode_npy
from benchmarks.bench_api import _probe, _state, _train, serve_process
from service.runtime import open_runtime
from service.settings import load_settings

N = 8
DEADLINE_S = 10.0
QUEUE_SAMPLES = 64
HEADERS = {"Content-Type": "application/x-npy", "Accept": "application/x-npy"}


def _rss_mb(pid: int, field: str) -> float:
    """``VmRSS`` (now) or ``VmHWM`` (peak so far) of a process, in MB (Linux /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _one_ms(http: httpx.Client, body: bytes, reps: int) -> float:
    times = []
    for _ in range(reps):
        started = time.perf_counter()
        http.post("/v1/sample", params={"n": N}, content=body, headers=HEADERS).raise_for_status()
        times.append((time.perf_counter() - started) * 1000.0)
    return statistics.median(times)


async def _capacity(url: str, body: bytes, clients: int, seconds: float) -> tuple[float, Counter[int]]:
    """Closed-loop clients for ``seconds``: answered requests per second, and the statuses seen."""
    statuses: Counter[int] = Counter()
    stop = time.perf_counter() + seconds
    async with httpx.AsyncClient(base_url=url, timeout=DEADLINE_S + 20) as http:

        async def client() -> None:
            while time.perf_counter() < stop:
                answer = await http.post("/v1/sample", params={"n": N}, content=body, headers=HEADERS)
                statuses[answer.status_code] += 1
                if answer.status_code == 503:
                    await asyncio.sleep(0.05)

        started = time.perf_counter()
        await asyncio.gather(*(client() for _ in range(clients)))
        return statuses[200] / (time.perf_counter() - started), statuses


async def _burst(url: str, body: bytes, count: int) -> Counter[str]:
    """``count`` requests at once, each on its own connection; their outcomes by status (or 'timeout')."""
    limits = httpx.Limits(max_connections=count, max_keepalive_connections=0)
    async with httpx.AsyncClient(base_url=url, timeout=DEADLINE_S + 20, limits=limits) as http:

        async def one(i: int) -> str:
            try:
                answer = await http.post("/v1/sample", params={"n": N, "seed": i}, content=body, headers=HEADERS)
            except httpx.TimeoutException:
                return "timeout"
            except httpx.TransportError as exc:
                return type(exc).__name__
            return str(answer.status_code)

        return Counter(await asyncio.gather(*(one(i) for i in range(count))))


def main(quick: bool) -> None:
    burst, capacity_s, clients = (40, 3.0, 4) if quick else (200, 10.0, 8)
    with tempfile.TemporaryDirectory(prefix="pwm-bench-overload-") as tmp:
        root = Path(tmp)
        checkpoint, version, preset = _train(root / "model", quick=True)  # sampling cost, not quality, matters
        settings = load_settings(data_dir=root / "var")
        with open_runtime(settings, with_buffer=False) as rt:
            rt.registry.register("world-model", version, checkpoint, preset)
        grid = 64
        body = encode_npy(_state(grid).astype(np.float16))
        api = {"max_samples_per_request": "64", "max_queued_samples": str(QUEUE_SAMPLES), "sample_deadline_s": "10"}
        with (
            serve_process(root / "var", api) as (url, pid),
            httpx.Client(base_url=url, timeout=DEADLINE_S + 20) as http,
        ):
            idle_ms = _one_ms(http, body, 5)
            idle_rss = _rss_mb(pid, "VmRSS")
            rps, capacity_statuses = asyncio.run(_capacity(url, body, clients, capacity_s))
            ctx = mp.get_context("spawn")
            ready, stop, out = ctx.Event(), ctx.Event(), ctx.Queue()
            probe = ctx.Process(target=_probe, args=(url, ready, stop, out))
            probe.start()
            if not ready.wait(60):
                raise RuntimeError("the /healthz prober did not start")
            started = time.perf_counter()
            outcomes = asyncio.run(_burst(url, body, burst))
            burst_s = time.perf_counter() - started
            stop.set()
            health: list[float] = out.get(timeout=60)
            probe.join()
            after_ms = _one_ms(http, body, 1)
            peak_rss = _rss_mb(pid, "VmHWM")
    shares = {k: f"{100.0 * v / burst:.0f} %" for k, v in sorted(outcomes.items())}
    print(f"preset {preset}, grid {grid}, n = {N}, queue bound {QUEUE_SAMPLES} samples, deadline {DEADLINE_S:.0f} s")
    print(f"idle request                 {idle_ms:8.1f} ms")
    print(f"capacity, {clients} clients          {rps:8.1f} req/s answered 200  (statuses {dict(capacity_statuses)})")
    print(f"burst of {burst:3d} at once        {burst_s:8.1f} s   outcomes {shares}  (target: no timeouts)")
    print(f"RSS idle / peak              {idle_rss:8.0f} / {peak_rss:.0f} MB  ratio {peak_rss / idle_rss:4.2f}x")
    print(f"next request after burst     {after_ms:8.1f} ms  ratio {after_ms / idle_ms:4.2f}x of idle (target <= 2x)")
    if health:
        p50, p99 = float(np.percentile(health, 50)), float(np.percentile(health, 99))
        print(f"/healthz during burst        p50 {p50:6.1f} ms  p99 {p99:6.1f} ms over {len(health)} probes")
