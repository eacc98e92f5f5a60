"""Serving sampled worlds: the current model reference, request batching and hot swap (loading a version and
its smoke test are ``service.model_loading``'s).

The service takes and returns arrays only: a (6, H, W) state in, (n, 2, H, W) samples out. Turning a request
body into a state is the caller's job (``service.wire_state`` builds states from the wire channels).

``SamplingService`` owns the model the server answers with. Requests wait in a queue; a batcher merges the ones
that arrive within ``max_wait_s`` of the oldest (up to ``max_batch_samples`` samples) into one forward pass, run
off the event loop on a single sampler thread (as TorchServe's ``batchSize``/``maxBatchDelay`` and Ray Serve's
``@serve.batch`` do). Requests that queued while a pass was running go at once in the next pass.

Hot swap: a watcher polls the registry; when another version is promoted it is loaded on a separate loader
thread (on the configured inference backend, whose exported graph the loader has compared with PyTorch's samples
for the same noise: ``worldmodel.inference``), smoke-tested (one sample of an empty state: right shape, finite,
in range) and only then swapped in by
replacing one reference. A pass takes the reference when it starts, so requests in flight finish on the old
model; a failed load or smoke test keeps the old model and is reported in ``status()``.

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
import logging
import math
import secrets
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from perception.grid import N_CHANNELS
from service.errors import DeadlineExceededError, NoModelError, OverloadedError
from service.model_loading import LoadedModel, ModelLoader, ServableModel, load_and_check, load_world_model
from service.registry import WORLD_MODEL, ModelRegistry, ModelVersion
from worldmodel.errors import InvalidRequestError, InvalidStateError

log = logging.getLogger(__name__)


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


@dataclass(frozen=True)
class ServingStatus:
    """What the service holds now, and the last swap that failed (the old model kept serving)."""

    version: str | None
    preset: str | None
    grid_size: int | None
    loaded_at: float | None
    swaps: int
    last_error: str | None
    failed_versions: dict[str, str] = field(default_factory=dict)
    backend: str | None = None  # the inference backend the held model samples with
    backend_warning: str | None = None  # why it is not the configured one (the model serves all the same)


class BatchObserver(Protocol):
    """Receives one call per forward pass (the API's metrics use it)."""

    def __call__(self, samples: int, requests: int, seconds: float) -> None: ...


@dataclass(frozen=True)
class AdmissionCounters:
    """The queue now and what happened to requests since start. A request reaches the model only in
    ``computed_requests``; shed ones never queued, expired and abandoned ones left before their pass (or, rarely,
    during it: a pass already running cannot be interrupted)."""

    queued_samples: int
    queued_requests: int
    admitted: int
    shed: int
    expired: int
    abandoned: int
    passes: int
    computed_requests: int
    computed_samples: int


@dataclass
class _Counts:
    admitted: int = 0
    shed: int = 0
    expired: int = 0
    abandoned: int = 0
    passes: int = 0
    computed_requests: int = 0
    computed_samples: int = 0


@dataclass(eq=False)  # identity, not field equality (fields hold arrays): the queue removes entries by identity
class _Pending:
    request: SampleRequest
    future: asyncio.Future[SampleResult]
    enqueued: float


class SamplingService:
    """The served model, request batching and hot swap. Create, ``await start()``, ``await sample(...)``."""

    def __init__(
        self,
        registry: ModelRegistry | None,
        loader: ModelLoader = load_world_model,
        *,
        max_samples: int = 64,
        max_batch_samples: int = 64,
        max_wait_s: float = 0.005,
        poll_s: float = 2.0,
        batching: bool = True,
        num_threads: int | None = None,
        retry_failed_s: float = 60.0,
        max_queued_samples: int | None = None,
        deadline_s: float | None = None,
        on_batch: BatchObserver | None = None,
        on_swap: Callable[[ModelVersion], None] | None = None,
    ) -> None:
        if max_samples < 1 or max_batch_samples < 1:
            raise ValueError("max_samples and max_batch_samples must be at least 1")
        if max_queued_samples is not None and max_queued_samples < max_samples:
            # Otherwise a request of the largest allowed n could never be admitted.
            raise ValueError(f"max_queued_samples ({max_queued_samples}) must be at least max_samples ({max_samples})")
        if deadline_s is not None and deadline_s <= 0:
            raise ValueError("deadline_s must be positive")
        self.max_queued_samples = max_queued_samples
        self.deadline_s = deadline_s
        self._registry = registry
        self._loader = loader
        self.max_samples = max_samples
        self.max_batch_samples = max_batch_samples
        self.max_wait_s = max(0.0, max_wait_s)
        self.poll_s = poll_s
        self.batching = batching
        self._retry_failed_s = retry_failed_s
        self._on_batch = on_batch
        self._on_swap = on_swap
        self._num_threads = num_threads
        self._loaded: LoadedModel | None = None
        self._swaps = 0
        self._last_error: str | None = None
        self._failed: dict[str, tuple[str, float]] = {}  # version -> (error, when)
        self._pending: deque[_Pending] = deque()
        self._queued = 0  # samples of the entries in _pending
        self._counts = _Counts()
        self._seconds_per_sample: float | None = None  # smoothed over recent passes, for Retry-After
        self._wakeup: asyncio.Event | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._background: set[asyncio.Task[bool]] = set()
        self._sampler: ThreadPoolExecutor | None = None
        self._loader_pool: ThreadPoolExecutor | None = None
        self._refresh_lock: asyncio.Lock | None = None

    def observe(
        self, on_batch: BatchObserver | None = None, on_swap: Callable[[ModelVersion], None] | None = None
    ) -> None:
        """Attach observers (the API's metrics) to a service built elsewhere."""
        if on_batch is not None:
            self._on_batch = on_batch
        if on_swap is not None:
            self._on_swap = on_swap
            if self._loaded is not None:
                on_swap(self._loaded.version)

    # -- lifecycle ------------------------------------------------------------------------------------------

    async def start(self, watch: bool = True) -> None:
        """Start the sampler thread and batcher; load the promoted model now; then watch for promotions."""
        self._wakeup = asyncio.Event()
        self._refresh_lock = asyncio.Lock()
        self._sampler = ThreadPoolExecutor(1, "pwm-sampler", initializer=self._init_sampler_thread)
        self._loader_pool = ThreadPoolExecutor(1, "pwm-model-loader")
        self._tasks.append(asyncio.create_task(self._batch_loop(), name="pwm-batcher"))
        if self._registry is not None:
            try:
                await self.refresh()
            except Exception as exc:  # an unreachable DB at start must not keep the server from starting
                self._last_error = f"could not read the registry: {exc}"
                log.warning("%s", self._last_error)
            if watch:
                self._tasks.append(asyncio.create_task(self._watch(), name="pwm-model-watch"))

    async def stop(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._tasks.clear()
        while self._pending:
            pending = self._pending.popleft()
            self._queued -= pending.request.n
            if not pending.future.done():
                pending.future.set_exception(NoModelError("the server is shutting down"))
        for pool in (self._sampler, self._loader_pool):
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)
        self._sampler = self._loader_pool = None

    def _init_sampler_thread(self) -> None:
        if self._num_threads:
            import torch

            torch.set_num_threads(self._num_threads)

    # -- what is served -------------------------------------------------------------------------------------

    @property
    def ready(self) -> bool:
        return self._loaded is not None

    @property
    def model_version(self) -> str | None:
        return self._loaded.version.version if self._loaded is not None else None

    @property
    def grid_size(self) -> int | None:
        return int(self._loaded.model.grid_size) if self._loaded is not None else None

    def counters(self) -> AdmissionCounters:
        """Queue depth and request outcomes since start (the API exports them as metrics)."""
        c = self._counts
        return AdmissionCounters(
            queued_samples=self._queued,
            queued_requests=len(self._pending),
            admitted=c.admitted,
            shed=c.shed,
            expired=c.expired,
            abandoned=c.abandoned,
            passes=c.passes,
            computed_requests=c.computed_requests,
            computed_samples=c.computed_samples,
        )

    def status(self) -> ServingStatus:
        loaded = self._loaded
        return ServingStatus(
            version=loaded.version.version if loaded else None,
            preset=loaded.version.preset if loaded else None,
            grid_size=int(loaded.model.grid_size) if loaded else None,
            loaded_at=loaded.loaded_at if loaded else None,
            swaps=self._swaps,
            last_error=self._last_error,
            failed_versions={v: err for v, (err, _) in self._failed.items()},
            backend=str(getattr(loaded.model, "backend", "pytorch")) if loaded else None,
            backend_warning=getattr(loaded.model, "backend_warning", None) if loaded else None,
        )

    def install(self, model: ServableModel, version: ModelVersion) -> None:
        """Serve ``model`` from now on (one reference assignment; passes already running keep the old one)."""
        self._loaded = LoadedModel(model=model, version=version, loaded_at=time.time())
        self._swaps += 1
        if self._on_swap is not None:
            self._on_swap(version)

    async def refresh(self) -> bool:
        """Look at the registry once; load, smoke-test and swap in a newly promoted version. True when swapped."""
        if self._registry is None or self._refresh_lock is None:
            return False
        async with self._refresh_lock:
            wanted = await asyncio.to_thread(self._registry.current, WORLD_MODEL)
            if wanted is None:
                return False
            loaded = self._loaded
            if loaded is not None and loaded.version.version == wanted.version:
                return False
            failed = self._failed.get(wanted.version)
            if failed is not None and time.monotonic() - failed[1] < self._retry_failed_s:
                return False
            loop = asyncio.get_running_loop()
            try:
                model = await loop.run_in_executor(self._loader_pool, self._load_and_check, wanted)
            except Exception as exc:
                self._last_error = f"version {wanted.version} failed to load: {exc}"
                self._failed[wanted.version] = (str(exc), time.monotonic())
                log.error("kept %s: %s", self.model_version or "no model", self._last_error)
                return False
            previous = self.model_version
            self.install(model, wanted)
            self._failed.pop(wanted.version, None)
            self._last_error = None
            backend = getattr(model, "backend", "pytorch")
            log.info("now serving %s %s on %s (was %s)", WORLD_MODEL, wanted.version, backend, previous or "none")
            return True

    def _load_and_check(self, version: ModelVersion) -> ServableModel:
        return load_and_check(self._loader, version)

    def refresh_soon(self) -> None:
        """Look at the registry now rather than at the next poll (after a promotion through this server)."""
        if self._refresh_lock is None:
            return
        task = asyncio.get_running_loop().create_task(self.refresh(), name="pwm-model-refresh")
        self._background.add(task)
        task.add_done_callback(self._background.discard)

    async def _watch(self) -> None:
        while True:
            await asyncio.sleep(self.poll_s)
            try:
                await self.refresh()
            except Exception as exc:  # the DB may be away for a while; keep serving and keep looking
                log.warning("model watch: %s", exc)

    # -- sampling -------------------------------------------------------------------------------------------

    def check(self, n: int, temperature: float) -> None:
        """Refuse arguments out of range before a request is queued."""
        if not 1 <= n <= self.max_samples:
            raise InvalidRequestError(f"n must be between 1 and {self.max_samples}, got {n}")
        if not (np.isfinite(temperature) and temperature > 0):
            raise InvalidRequestError(f"temperature must be a positive number, got {temperature}")

    async def sample(
        self,
        state: NDArray[np.float32],
        n: int,
        temperature: float = 1.0,
        seed: int | None = None,
        keep_observed: bool = False,
        deadline_s: float | None = None,
    ) -> SampleResult:
        """Queue one request and wait for its samples. ``seed`` None draws a fresh one (reported back).

        ``deadline_s`` lowers the service's deadline for this request (it never raises it). Raises
        ``OverloadedError`` when the queue is full and ``DeadlineExceededError`` when the deadline passes."""
        self.check(n, temperature)
        loaded = self._loaded
        if loaded is None:
            raise NoModelError("no world model is loaded yet: train one (pwm train) or promote a version")
        model_cap = getattr(loaded.model, "max_samples", None)
        if model_cap is not None and n > int(model_cap):
            raise InvalidRequestError(f"n must be at most {model_cap} for the served model {self.model_version}")
        size = int(loaded.model.grid_size)
        if state.shape != (N_CHANNELS, size, size):
            raise InvalidStateError(f"state is {state.shape[1:]} cells; the served model's grid is {size}x{size}")
        if self._wakeup is None:
            raise NoModelError("the sampling service is not started")
        request = SampleRequest(
            state=state,
            n=n,
            temperature=float(temperature),
            seed=int(seed) if seed is not None else secrets.randbits(31),
            keep_observed=bool(keep_observed),
        )
        if self.max_queued_samples is not None and self._queued + n > self.max_queued_samples:
            self._counts.shed += 1
            raise OverloadedError(
                f"the sampling queue is full ({self._queued} of {self.max_queued_samples} samples waiting); "
                "retry later",
                retry_after_s=self._retry_after_s(),
            )
        timeout = self.deadline_s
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
        assert self._wakeup is not None
        loop = asyncio.get_running_loop()
        while True:
            while not self._pending:
                self._wakeup.clear()
                await self._wakeup.wait()
            # The deadline counts from the oldest request's arrival: requests that queued during the last
            # pass have waited already and go now.
            deadline = self._pending[0].enqueued + self.max_wait_s
            while self.batching and self._queued < self.max_batch_samples:
                remaining = deadline - time.perf_counter()
                if remaining <= 0:
                    break
                self._wakeup.clear()
                try:
                    await asyncio.wait_for(self._wakeup.wait(), remaining)
                except TimeoutError:
                    break
            if not self._pending:
                continue  # every waiting request was cancelled or expired meanwhile
            batch = self._take_batch()
            batch = [p for p in batch if not p.future.done()]  # a client that went away cancelled its future
            if not batch:
                continue
            loaded = self._loaded  # taken once: this pass runs on this model even if a swap happens meanwhile
            if loaded is None:
                for p in batch:
                    p.future.set_exception(NoModelError("no world model is loaded"))
                continue
            started = time.perf_counter()
            total = sum(p.request.n for p in batch)
            self._counts.passes += 1
            self._counts.computed_requests += len(batch)
            self._counts.computed_samples += total
            try:
                outputs = await loop.run_in_executor(self._sampler, _forward, loaded.model, [p.request for p in batch])
            except Exception as exc:
                for p in batch:
                    if not p.future.done():
                        p.future.set_exception(exc)
                continue
            seconds = time.perf_counter() - started
            per_sample = seconds / total
            previous = self._seconds_per_sample
            self._seconds_per_sample = per_sample if previous is None else 0.8 * previous + 0.2 * per_sample
            if self._on_batch is not None:
                self._on_batch(total, len(batch), seconds)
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
                        )
                    )

    def _take_batch(self) -> list[_Pending]:
        batch = [self._pending.popleft()]
        total = batch[0].request.n
        if self.batching:
            while self._pending and total + self._pending[0].request.n <= self.max_batch_samples:
                nxt = self._pending.popleft()
                batch.append(nxt)
                total += nxt.request.n
        self._queued -= total
        return batch


def _forward(model: ServableModel, requests: Sequence[SampleRequest]) -> list[NDArray[np.float32]]:
    """One pass for several requests: the model's merged sampler when it has one, else one call each."""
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
