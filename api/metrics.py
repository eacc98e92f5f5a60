"""Prometheus metrics of one app, in a registry of its own (two apps in one process never collide).

Request latency is labelled by route template (``/v1/logs/{log_id}``), never by raw path, so label cardinality
stays bounded. Sampling reports every forward pass; buffer and training figures, and the sampling queue's depth
and admission outcomes (shed, expired, abandoned), are read at scrape time.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector
from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.job_payloads import JobProgress
from service.jobs import JobQueue
from service.scheduler import ROUND_KINDS
from service.serving import AdmissionCounters

METRICS_MEDIA_TYPE = "text/plain; version=0.0.4; charset=utf-8"
_LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
_BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)


@dataclass(frozen=True)
class StateSnapshot:
    """Figures read from the database when metrics are scraped."""

    replay_samples: int | None = None
    replay_logs: int | None = None
    replay_bytes: int | None = None
    training_jobs: dict[str, int] = field(default_factory=dict)  # status -> count of round jobs
    training_round: int | None = None
    training_step: int | None = None


def read_snapshot(jobs: JobQueue, buffer: Any | None) -> StateSnapshot:
    """Buffer size and fine-tune state as the database holds them now (blocking: call off the event loop)."""
    counts: dict[str, int] = {}
    for kind, by_status in jobs.counts().items():
        if kind in ROUND_KINDS:
            for status, count in by_status.items():
                counts[status] = counts.get(status, 0) + count
    # The running round job's figures; the newest round job's when none runs.
    running = [j for kind in ROUND_KINDS for j in jobs.recent(kind=kind, status="running", limit=1)]
    newest = running or [j for kind in ROUND_KINDS for j in jobs.recent(kind=kind, limit=1)]
    newest.sort(key=lambda j: j.id, reverse=True)
    progress = JobProgress.model_validate(newest[0].progress if newest else {})
    stats = buffer.stats() if buffer is not None else None
    return StateSnapshot(
        replay_samples=getattr(stats, "samples", None),
        replay_logs=getattr(stats, "logs", None),
        replay_bytes=getattr(stats, "bytes", None),
        training_jobs=counts,
        training_round=progress.round,
        training_step=progress.step,
    )


class _AdmissionCollector(Collector):
    """The sampling service's queue and admission counters, read when scraped (the service owns the counts)."""

    def __init__(self) -> None:
        self.read: Callable[[], AdmissionCounters] | None = None

    def collect(self) -> Iterator[Metric]:
        if self.read is None:
            return
        c = self.read()
        yield GaugeMetricFamily("pwm_sample_queue_samples", "samples waiting for the model", value=c.queued_samples)
        yield GaugeMetricFamily(
            "pwm_sample_queue_requests", "sampling requests waiting for the model", value=c.queued_requests
        )
        for name, help_text, value in (
            ("pwm_sample_admitted", "sampling requests admitted to the queue", c.admitted),
            ("pwm_sample_shed", "sampling requests refused because the queue was full (503)", c.shed),
            ("pwm_sample_expired", "sampling requests past their deadline (504, work dropped)", c.expired),
            ("pwm_sample_abandoned", "sampling requests whose client went away before their samples", c.abandoned),
            ("pwm_sample_model_requests", "sampling requests that reached the model", c.computed_requests),
        ):
            yield CounterMetricFamily(name, help_text, value=value)


class ApiMetrics:
    """The app's collectors; ``RequestTimer`` times every request into ``request_seconds``."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.request_seconds = Histogram(
            "pwm_http_request_duration_seconds",
            "HTTP request latency by route template",
            ["method", "route", "status"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.samples_served = Counter("pwm_samples_served", "sampled worlds returned", registry=r)
        self.sample_requests = Counter(
            "pwm_sample_requests", "sampling requests answered by response format", ["format"], registry=r
        )
        self.batch_samples = Histogram(
            "pwm_sample_batch_samples", "samples per merged forward pass", buckets=_BATCH_BUCKETS, registry=r
        )
        self.batch_requests = Histogram(
            "pwm_sample_batch_requests", "requests merged into one forward pass", buckets=_BATCH_BUCKETS, registry=r
        )
        self.batch_seconds = Histogram(
            "pwm_sample_batch_duration_seconds", "forward pass time", buckets=_LATENCY_BUCKETS, registry=r
        )
        self.model_info = Info("pwm_model", "served world-model version", registry=r)
        self.model_swaps = Counter("pwm_model_swaps", "models loaded and swapped in", registry=r)
        self.replay_samples = Gauge("pwm_replay_samples", "samples in the replay buffer", registry=r)
        self.replay_logs = Gauge("pwm_replay_logs", "drive logs known to the buffer", registry=r)
        self.replay_bytes = Gauge("pwm_replay_blob_bytes", "bytes of sample blobs", registry=r)
        self.training_jobs = Gauge(
            "pwm_training_jobs",
            "jobs of training rounds (pseudo-gt, fine-tune, evaluate) by status",
            ["status"],
            registry=r,
        )
        self.training_round = Gauge("pwm_training_round", "continual-learning round of the newest job", registry=r)
        self.training_step = Gauge("pwm_training_step", "step of the running round job", registry=r)
        self.client_disconnects = Counter(
            "pwm_client_disconnects", "requests whose client went away before the answer", ["route"], registry=r
        )
        self._admission = _AdmissionCollector()
        r.register(self._admission)
        self.model_info.info({"version": "none"})

    def watch_sampling(self, read: Callable[[], AdmissionCounters]) -> None:
        """Export the sampling service's queue depth and admission counters from now on."""
        self._admission.read = read

    def observe_disconnect(self, route: str) -> None:
        self.client_disconnects.labels(route=route).inc()

    def observe_batch(self, samples: int, requests: int, seconds: float) -> None:
        self.batch_samples.observe(samples)
        self.batch_requests.observe(requests)
        self.batch_seconds.observe(seconds)

    def observe_swap(self, version: str, preset: str) -> None:
        self.model_info.info({"version": version, "preset": preset})
        self.model_swaps.inc()

    def apply(self, snapshot: StateSnapshot) -> None:
        for gauge, value in (
            (self.replay_samples, snapshot.replay_samples),
            (self.replay_logs, snapshot.replay_logs),
            (self.replay_bytes, snapshot.replay_bytes),
            (self.training_round, snapshot.training_round),
            (self.training_step, snapshot.training_step),
        ):
            if value is not None:
                gauge.set(value)
        for status in ("queued", "running", "done", "failed"):
            self.training_jobs.labels(status=status).set(snapshot.training_jobs.get(status, 0))

    def render(self) -> bytes:
        return generate_latest(self.registry)


class RequestTimer:
    """Pure ASGI middleware timing every request (no body buffering, so streamed uploads stay streamed)."""

    def __init__(self, app: ASGIApp, metrics: ApiMetrics) -> None:
        self.app = app
        self.histogram = metrics.request_seconds

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status = {"code": 500}

        async def send_wrapper(message: Message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        except ClientDisconnect:
            status["code"] = 499  # the client went away mid-request (nginx's code): not a server failure
            raise
        finally:
            # The router left the matched route in the scope: label by its template, not the raw path.
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            elapsed = time.perf_counter() - started
            self.histogram.labels(scope.get("method", "?"), template, str(status["code"])).observe(elapsed)
