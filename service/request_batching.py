"""Request batching for a served model: admission, deadlines and merging queued requests into forward passes.

Requests wait in a queue; the batcher merges the ones that arrive within ``max_wait_s`` of the oldest (up to
``max_batch_samples`` samples; the knobs are a :class:`BatchingConfig`) into one forward pass, run off the event
loop on a single sampler thread (as TorchServe's ``batchSize``/``maxBatchDelay`` and Ray Serve's ``@serve.batch``
do). Requests that queued while a pass was running go at once in the next pass. Each pass takes the model the
service holds when it starts, so a hot swap (``service.serving``) never changes the model under a running pass.

Admission: the queue is bounded in samples, not requests (one ``n=64`` request weighs as much as 64 ``n=1``
ones): a request that would take the queued samples past ``max_queued_samples`` is refused at once
(``OverloadedError``, with a retry delay estimated from recent passes) instead of making everyone wait. Each
request has a deadline (``deadline_s``, which a caller may only lower); when it passes, the caller gets
``DeadlineExceededError`` and its queued work is dropped. A caller that goes away (its task is cancelled: the
API cancels it when the client disconnects) has its entry removed from the queue, so abandoned work never
reaches the model. ``counters()`` reports the queue depth and what was shed, expired, abandoned and computed.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, fields, replace
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from service.errors import DeadlineExceededError, NoModelError, OverloadedError
from service.model_loading import LoadedModel, ServableModel
from service.threads import lower_thread_priority


@dataclass(frozen=True)
class SampleRequest:
    """One request: a (6, H, W) probability-space state and how to sample it. ``seed`` is always set."""

    state: NDArray[np.float32]
    n: int
    temperature: float = 1.0
    seed: int = 0
    keep_observed: bool = False


@dataclass(frozen=True)
class SampleResult:
    """Samples (n, 2, H, W) float32 (road probability, intensity) and where they came from."""

    samples: NDArray[np.float32]
    model_version: str
    seed: int
    batch_samples: int  # samples in the forward pass this request travelled in
    batch_requests: int
    queue_ms: float
    compute_ms: float
    # The temperature fitted for the mean road probability of the model that sampled (1.0: none fitted).
    road_temperature: float = 1.0


class BatchObserver(Protocol):
    """Receives one call per forward pass (the API's metrics use it)."""

    def __call__(self, samples: int, requests: int, seconds: float) -> None: ...


@dataclass(frozen=True)
class BatchingConfig:
    """How the batcher merges and bounds requests. ``merge`` False runs each request in a pass of its own;
    ``niceness`` and ``num_threads`` are the sampler thread's; ``max_queued_samples`` None leaves the queue
    unbounded and ``deadline_s`` None lets requests wait for ever."""

    max_batch_samples: int = 64
    max_wait_s: float = 0.005
    merge: bool = True
    num_threads: int | None = None
    niceness: int = 0
    max_queued_samples: int | None = None
    deadline_s: float | None = None

    def __post_init__(self) -> None:
        if self.max_batch_samples < 1:
            raise ValueError("max_batch_samples must be at least 1")
        if self.deadline_s is not None and self.deadline_s <= 0:
            raise ValueError("deadline_s must be positive")


@dataclass
class AdmissionCounters:
    """The queue now and what happened to requests since start. A request reaches the model only in
    ``computed_requests``; shed ones never queued, expired and abandoned ones left before their pass (or, rarely,
    during it: a pass already running cannot be interrupted). ``counters()`` hands out a copy; the batcher
    tallies in its own instance."""

    queued_samples: int
    queued_requests: int
    admitted: int
    shed: int
    expired: int
    abandoned: int
    passes: int
    computed_requests: int
    computed_samples: int

    @classmethod
    def zero(cls) -> AdmissionCounters:
        return cls(**dict.fromkeys((f.name for f in fields(cls)), 0))


@dataclass(eq=False)  # identity, not field equality (fields hold arrays): the queue removes entries by identity
class _Pending:
    request: SampleRequest
    future: asyncio.Future[SampleResult]
    enqueued: float


class RequestBatcher:
    """The queue of sample requests and the loop that runs them in merged passes on ``current()``'s model.

    ``start()`` (inside the event loop) starts the sampler thread and the loop; ``submit`` queues a checked
    request and waits for its samples; ``stop()`` fails whatever still waits."""

    def __init__(
        self,
        current: Callable[[], LoadedModel | None],
        config: BatchingConfig = BatchingConfig(),
        on_batch: BatchObserver | None = None,
    ) -> None:
        self._current = current
        self.config = config
        self.on_batch = on_batch
        self._pending: deque[_Pending] = deque()
        self._queued = 0  # samples of the entries in _pending
        self._counts = AdmissionCounters.zero()  # the queue fields stay 0 here: counters() fills them in
        self._seconds_per_sample: float | None = None  # smoothed over recent passes, for Retry-After
        self._wakeup: asyncio.Event | None = None
        self._task: asyncio.Task[None] | None = None
        self._sampler: ThreadPoolExecutor | None = None

    @property
    def started(self) -> bool:
        return self._wakeup is not None

    def start(self) -> None:
        """Start the sampler thread and the batch loop (call from the running event loop)."""
        self._wakeup = asyncio.Event()
        self._sampler = ThreadPoolExecutor(1, "pwm-sampler", initializer=self._init_sampler_thread)
        self._task = asyncio.create_task(self._batch_loop(), name="pwm-batcher")

    async def stop(self) -> None:
        """Stop the loop and fail every request still waiting (the server is going down)."""
        await cancel_task(self._task)
        self._task = None
        while self._pending:
            pending = self._pending.popleft()
            self._queued -= pending.request.n
            if not pending.future.done():
                pending.future.set_exception(NoModelError("the server is shutting down"))
        if self._sampler is not None:
            self._sampler.shutdown(wait=True, cancel_futures=True)
            self._sampler = None

    def _init_sampler_thread(self) -> None:
        # A forward pass is seconds of CPU on a small host; at the loop's priority it delays every probe queued
        # behind it (benchmarks/bench_faults_health.py measures both).
        lower_thread_priority(self.config.niceness)
        if self.config.num_threads:
            import torch

            torch.set_num_threads(self.config.num_threads)

    def counters(self) -> AdmissionCounters:
        """Queue depth and request outcomes since start (the API exports them as metrics)."""
        return replace(self._counts, queued_samples=self._queued, queued_requests=len(self._pending))

    async def submit(self, request: SampleRequest, deadline_s: float | None = None) -> SampleResult:
        """Queue ``request`` (already checked against the model) and wait for its samples.

        ``deadline_s`` lowers the batcher's deadline for this request (it never raises it). Raises
        ``OverloadedError`` when the queue is full and ``DeadlineExceededError`` when the deadline passes."""
        if self._wakeup is None:
            raise NoModelError("the sampling service is not started")
        n = request.n
        bound = self.config.max_queued_samples
        if bound is not None and self._queued + n > bound:
            self._counts.shed += 1
            raise OverloadedError(
                f"the sampling queue is full ({self._queued} of {bound} samples waiting); retry later",
                retry_after_s=self._retry_after_s(),
            )
        timeout = self.config.deadline_s
        if deadline_s is not None:
            timeout = deadline_s if timeout is None else min(timeout, deadline_s)
        future: asyncio.Future[SampleResult] = asyncio.get_running_loop().create_future()
        pending = _Pending(request, future, time.perf_counter())
        future.add_done_callback(lambda _: self._forget(pending))
        self._pending.append(pending)
        self._queued += n
        self._counts.admitted += 1
        self._wakeup.set()
        try:
            if timeout is None:
                return await future
            # On time-out wait_for cancels the future: _forget takes the entry out of the queue.
            return await asyncio.wait_for(future, timeout)
        except TimeoutError:
            self._counts.expired += 1
            raise DeadlineExceededError(
                f"no samples within the {timeout:.3g} s deadline; the request was dropped"
            ) from None
        except asyncio.CancelledError:
            self._counts.abandoned += 1  # the caller went away; its future is cancelled with it
            raise

    def _forget(self, pending: _Pending) -> None:
        """Take a cancelled request out of the queue at once (it no longer counts against the bound)."""
        if not pending.future.cancelled():
            return
        try:
            self._pending.remove(pending)
        except ValueError:
            return  # the batcher took it already (and skips it: its future is done)
        self._queued -= pending.request.n

    def _retry_after_s(self) -> int:
        """Seconds until the queue has likely drained, from recent pass times (at least 1, at most 60)."""
        if self._seconds_per_sample is None:
            return 1
        return max(1, min(60, math.ceil(self._queued * self._seconds_per_sample)))

    async def _batch_loop(self) -> None:
        while True:
            await self._gather()
            if not self._pending:
                continue  # every waiting request was cancelled or expired meanwhile
            batch = [p for p in self._take_batch() if not p.future.done()]  # gone clients cancelled theirs
            if not batch:
                continue
            loaded = self._current()  # taken once: this pass runs on this model even if a swap happens meanwhile
            if loaded is None:
                for p in batch:
                    p.future.set_exception(NoModelError("no world model is loaded"))
                continue
            await self._run_pass(loaded, batch)
            del loaded, batch  # not held while the next batch gathers: a model swapped out meanwhile is freed now

    async def _gather(self) -> None:
        """Wait for a first request, then for more until the batch is full or the oldest has waited max_wait_s."""
        assert self._wakeup is not None
        while not self._pending:
            self._wakeup.clear()
            await self._wakeup.wait()
        # The deadline counts from the oldest request's arrival: requests that queued during the last
        # pass have waited already and go now.
        deadline = self._pending[0].enqueued + max(0.0, self.config.max_wait_s)
        while self.config.merge and self._queued < self.config.max_batch_samples:
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                return
            self._wakeup.clear()
            try:
                await asyncio.wait_for(self._wakeup.wait(), remaining)
            except TimeoutError:
                return

    def _take_batch(self) -> list[_Pending]:
        batch = [self._pending.popleft()]
        total = batch[0].request.n
        if self.config.merge:
            while self._pending and total + self._pending[0].request.n <= self.config.max_batch_samples:
                nxt = self._pending.popleft()
                batch.append(nxt)
                total += nxt.request.n
        self._queued -= total
        return batch

    async def _run_pass(self, loaded: LoadedModel, batch: list[_Pending]) -> None:
        """One forward pass for ``batch`` on the sampler thread; each request's future gets its share."""
        started = time.perf_counter()
        total = sum(p.request.n for p in batch)
        self._counts.passes += 1
        self._counts.computed_requests += len(batch)
        self._counts.computed_samples += total
        loop = asyncio.get_running_loop()
        try:
            outputs = await loop.run_in_executor(self._sampler, forward_pass, loaded.model, [p.request for p in batch])
        except Exception as exc:
            for p in batch:
                if not p.future.done():
                    p.future.set_exception(exc)
            return
        seconds = time.perf_counter() - started
        per_sample = seconds / total
        previous = self._seconds_per_sample
        self._seconds_per_sample = per_sample if previous is None else 0.8 * previous + 0.2 * per_sample
        if self.on_batch is not None:
            self.on_batch(total, len(batch), seconds)
        for p, samples in zip(batch, outputs, strict=True):
            if not p.future.done():
                p.future.set_result(
                    SampleResult(
                        samples=samples,
                        model_version=loaded.version.version,
                        seed=p.request.seed,
                        batch_samples=total,
                        batch_requests=len(batch),
                        queue_ms=(started - p.enqueued) * 1000.0,
                        compute_ms=seconds * 1000.0,
                        road_temperature=float(getattr(loaded.model, "road_temperature", 1.0)),
                    )
                )


async def cancel_task(task: asyncio.Task[None] | None) -> None:
    """Cancel ``task`` (None: nothing to stop) and wait until it has ended."""
    if task is None:
        return
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task


def forward_pass(model: ServableModel, requests: Sequence[SampleRequest]) -> list[NDArray[np.float32]]:
    """One pass for several requests: the model's merged sampler when it has one, else one call each. The
    samples of each request are those of its own ``model.sample`` call up to float rounding (same seeds)."""
    sample_many: Any = getattr(model, "sample_many", None)
    if sample_many is not None and len(requests) > 1:
        outputs = sample_many(
            [r.state for r in requests],
            [r.n for r in requests],
            temperatures=[r.temperature for r in requests],
            seeds=[r.seed for r in requests],
            keep_observed=[r.keep_observed for r in requests],
        )
        return [np.asarray(o) for o in outputs]
    return [
        np.asarray(model.sample(r.state, r.n, temperature=r.temperature, seed=r.seed, keep_observed=r.keep_observed))
        for r in requests
    ]
