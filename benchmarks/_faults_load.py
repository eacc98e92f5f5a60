"""The fault benchmark's steady load and its health-check burst.

``Sampler`` is one client thread posting ``POST /v1/sample`` at a fixed rate for the whole run; it records each
request's start, status (0: no HTTP answer at all) and latency, and the model version each answer names, so that a
fault's window can be read back from the record afterwards. ``health_burst`` times ``/healthz`` and ``/readyz``
while a burst of sampling requests runs beside them.
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import httpx
import numpy as np

from api.npy import encode_b64_npy
from perception.grid import N_CHANNELS, UNSEEN_ROAD, Channel


def blank_request(grid_size: int, seed: int = 0) -> dict[str, object]:
    """A sampling request on an empty state (nothing observed: the model imagines the whole world)."""
    state = np.zeros((N_CHANNELS, grid_size, grid_size), dtype=np.float32)
    state[Channel.ROAD] = UNSEEN_ROAD
    return {"state": encode_b64_npy(state), "n": 1, "seed": seed}


@dataclass(frozen=True)
class Request:
    start: float  # time.monotonic()
    status: int  # 0 when nothing answered
    latency_s: float
    model_version: str | None


@dataclass
class Sampler:
    url: str
    grid_size: int
    rate_hz: float = 2.0
    requests: list[Request] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="sampler", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30)

    def _run(self) -> None:
        body = blank_request(self.grid_size)
        period = 1.0 / self.rate_hz
        next_at = time.monotonic()
        with httpx.Client(timeout=10) as client:
            while not self._stop.is_set():
                start = time.monotonic()
                status, version = 0, None
                try:
                    answer = client.post(f"{self.url}/v1/sample", json=body)
                    status = answer.status_code
                    if status == 200:
                        version = str(answer.json().get("model_version"))
                except httpx.HTTPError:
                    pass
                self.requests.append(Request(start, status, time.monotonic() - start, version))
                next_at = max(next_at + period, time.monotonic())  # a fixed rate; no catching up after a stall
                self._stop.wait(next_at - time.monotonic())

    def window(self, start: float, end: float) -> list[Request]:
        return [r for r in list(self.requests) if start <= r.start <= end]

    def recovered_at(self, after: float) -> float | None:
        """The start of the first request after ``after`` from which on every request succeeded (None: not yet)."""
        seen = [r for r in list(self.requests) if r.start >= after]
        good: float | None = None
        for r in seen:
            if r.status == 200:
                good = r.start if good is None else good
            else:
                good = None
        return good


def _p99(values: list[float]) -> float:
    return float(np.percentile(np.asarray(values), 99)) if values else float("nan")


def _probe_loop(url: str, go: Any, stop: Any, out: Any) -> None:
    """Poll ``/healthz`` and ``/readyz`` back to back from ``go`` until ``stop`` is set; send the latencies (ms)
    to ``out``."""
    timings: dict[str, list[float]] = {"healthz": [], "readyz": []}
    with httpx.Client(timeout=10) as client:
        client.get(f"{url}/healthz")  # the connection is open before the burst
        go.wait()
        while not stop.is_set():
            for path in timings:
                start = time.perf_counter()
                client.get(f"{url}/{path}")
                timings[path].append((time.perf_counter() - start) * 1000)
            time.sleep(0.02)
    out.send(timings)
    out.close()


def _burst(url: str, body: dict[str, object], requests: int, clients: int, niceness: int, go: Any, out: Any) -> None:
    """Post ``requests`` sampling requests from ``clients`` threads at ``niceness`` (``go`` set as they start);
    send (statuses, seconds)."""
    if niceness:
        os.nice(niceness)
    go.set()

    def one(_: int) -> int:
        try:
            return httpx.post(f"{url}/v1/sample", json=body, timeout=60).status_code
        except httpx.HTTPError:
            return 0

    started = time.monotonic()
    with ThreadPoolExecutor(clients) as pool:
        statuses = list(pool.map(one, range(requests)))
    out.send((statuses, time.monotonic() - started))
    out.close()


def health_burst(
    url: str, grid_size: int, requests: int = 200, clients: int = 4, client_niceness: int = 0
) -> dict[str, float]:
    """p50/p99 of ``/healthz`` and ``/readyz`` (ms) polled back to back while ``requests`` sampling requests run
    from ``clients`` threads; also how many of those sampling requests were not answered 200, and their rate.

    The prober and the sampling clients are processes of their own, as an orchestrator's probe and a robot are:
    polled from a thread beside the clients, the prober also timed its own wait for their interpreter's lock.
    ``client_niceness`` runs the clients below the service's priority: on a 2-core machine, clients that encode and
    decode their bodies at the service's priority take the CPU a remote client would not (both are reported)."""
    body = blank_request(grid_size, seed=1)
    context = multiprocessing.get_context("spawn")
    go, stop = context.Event(), context.Event()
    receive, send = context.Pipe(duplex=False)
    prober = context.Process(target=_probe_loop, args=(url, go, stop, send), daemon=True)
    prober.start()
    send.close()
    answers, sent = context.Pipe(duplex=False)
    args = (url, body, requests, clients, client_niceness, go, sent)
    burst = context.Process(target=_burst, args=args, daemon=True)
    try:
        burst.start()
        sent.close()
        statuses, burst_s = answers.recv()
        burst.join(timeout=10)
    finally:
        stop.set()
    timings: dict[str, list[float]] = receive.recv() if receive.poll(30) else {"healthz": [], "readyz": []}
    prober.join(timeout=10)
    out = {f"{path}_p99_ms": _p99(values) for path, values in timings.items()}
    out |= {f"{path}_p50_ms": float(np.median(values)) for path, values in timings.items() if values}
    out["probes"] = float(sum(len(v) for v in timings.values()))
    out["sample_not_200"] = float(sum(1 for s in statuses if s != 200))
    out["sample_rps"] = requests / burst_s  # what the probes' latency was bought with: a slower burst is easier
    return out
