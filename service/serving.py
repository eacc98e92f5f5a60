"""Serving sampled worlds: the model the server answers with, hot swap, and sampling through the request batcher
(``service.request_batching``; loading a version and its smoke test are ``service.model_loading``'s).

The service takes and returns arrays only: a (6, H, W) state in, (n, 2, H, W) samples out. Turning a request
body into a state is the caller's job (``service.wire_state`` builds states from the wire channels).

Hot swap: a watcher polls the registry; when another version is promoted it is loaded on a separate loader
thread (on the configured inference backend, whose exported graph the loader has compared with PyTorch's samples
for the same noise: ``worldmodel.inference``), smoke-tested (one sample of an empty state: right shape, finite,
in range) and only then swapped in by replacing one reference. A pass takes the reference when it starts, so
requests in flight finish on the old model; a failed load or smoke test keeps the old model and is reported in
``status()``. Nothing else holds the old model, so it is freed once the last pass on it ends; the heap it occupied
is then handed back to the operating system (``service.memory``: otherwise the allocator keeps it, and an API that
swaps a model per continual round grows).
"""

from __future__ import annotations

import asyncio
import logging
import secrets
import time
import weakref
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from perception.grid import N_CHANNELS
from service.errors import NoModelError
from service.memory import limit_arenas, release_memory
from service.model_loading import LoadedModel, ModelLoader, ServableModel, load_and_check, load_world_model
from service.registry import WORLD_MODEL, ModelRegistry, ModelVersion
from service.request_batching import (
    AdmissionCounters,
    BatchingConfig,
    BatchObserver,
    RequestBatcher,
    SampleRequest,
    SampleResult,
    cancel_task,
)
from service.threads import lower_thread_priority
from worldmodel.errors import InvalidRequestError, InvalidStateError

if TYPE_CHECKING:
    from service.settings import Settings

# Tests and the API name these through this module, the service's front.
__all__ = [
    "AdmissionCounters",
    "BatchingConfig",
    "SampleResult",
    "SamplingService",
    "ServableModel",
    "ServingConfig",
    "ServingStatus",
]

log = logging.getLogger(__name__)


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


@dataclass(frozen=True)
class ServingConfig:
    """What a :class:`SamplingService` allows and how often it looks for a promoted model; ``batching`` is its
    batcher's. A failed version is tried again after ``retry_failed_s``. ``release_memory`` limits malloc's arenas
    at start and returns a swapped-out model's heap to the operating system once it is freed (``service.memory``;
    off only for the memory benchmark's baseline)."""

    max_samples: int = 64
    poll_s: float = 2.0
    retry_failed_s: float = 60.0
    batching: BatchingConfig = field(default_factory=BatchingConfig)
    release_memory: bool = True

    def __post_init__(self) -> None:
        if self.max_samples < 1:
            raise ValueError("max_samples must be at least 1")
        queued = self.batching.max_queued_samples
        if queued is not None and queued < self.max_samples:
            # Otherwise a request of the largest allowed n could never be admitted.
            raise ValueError(f"max_queued_samples ({queued}) must be at least max_samples ({self.max_samples})")

    @classmethod
    def from_settings(cls, settings: Settings) -> ServingConfig:
        """The API's serving: ``api.*`` for the bounds and the batching, ``threads.api*`` for the sampler thread."""
        api, threads = settings.api, settings.threads
        batching = BatchingConfig(
            max_batch_samples=api.max_batch_size,
            max_wait_s=api.max_batch_wait_ms / 1000.0,
            num_threads=threads.api,
            niceness=threads.api_niceness,
            max_queued_samples=api.max_queued_samples,
            deadline_s=api.sample_deadline_s,
        )
        return cls(max_samples=api.max_samples_per_request, poll_s=api.model_poll_s, batching=batching)


class SamplingService:
    """The served model and its hot swap; requests go through a :class:`RequestBatcher`. Create,
    ``await start()``, ``await sample(...)``."""

    def __init__(
        self,
        registry: ModelRegistry | None,
        loader: ModelLoader = load_world_model,
        config: ServingConfig = ServingConfig(),
        *,
        on_batch: BatchObserver | None = None,
        on_swap: Callable[[ModelVersion], None] | None = None,
    ) -> None:
        self._registry = registry
        self._loader = loader
        self.config = config
        self._on_swap = on_swap
        self._loaded: LoadedModel | None = None
        self._swaps = 0
        self._last_error: str | None = None
        self._failed: dict[str, tuple[str, float]] = {}  # version -> (error, when)
        self._batcher = RequestBatcher(lambda: self._loaded, config.batching, on_batch)
        self._watcher: asyncio.Task[None] | None = None
        self._background: set[asyncio.Task[bool]] = set()
        self._loader_pool: ThreadPoolExecutor | None = None
        self._loader_niced = False  # set once the loader thread has been lowered below the event loop
        self._refresh_lock: asyncio.Lock | None = None
        # The model a swap replaced, until it is freed (a pass in flight may still hold it); then its heap is released.
        self._replaced: weakref.ref[ServableModel] | None = None

    def observe(
        self, on_batch: BatchObserver | None = None, on_swap: Callable[[ModelVersion], None] | None = None
    ) -> None:
        """Attach observers (the API's metrics) to a service built elsewhere."""
        if on_batch is not None:
            self._batcher.on_batch = on_batch
        if on_swap is not None:
            self._on_swap = on_swap
            if self._loaded is not None:
                on_swap(self._loaded.version)

    # -- lifecycle ------------------------------------------------------------------------------------------

    async def start(self, watch: bool = True) -> None:
        """Start the sampler thread and batcher; load the promoted model now; then watch for promotions."""
        if self.config.release_memory:
            limit_arenas()  # before the sampler and loader threads exist: they get no arena of their own each
        self._refresh_lock = asyncio.Lock()
        self._loader_pool = ThreadPoolExecutor(1, "pwm-model-loader")
        self._batcher.start()
        if self._registry is not None:
            try:
                await self.refresh()
            except Exception as exc:  # an unreachable DB at start must not keep the server from starting
                self._last_error = f"could not read the registry: {exc}"
                log.warning("%s", self._last_error)
            if watch:
                self._watcher = asyncio.create_task(self._watch(), name="pwm-model-watch")

    async def stop(self) -> None:
        await cancel_task(self._watcher)
        self._watcher = None
        await self._batcher.stop()
        if self._loader_pool is not None:
            self._loader_pool.shutdown(wait=True, cancel_futures=True)
            self._loader_pool = None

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
        return self._batcher.counters()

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
        previous = self._loaded
        self._loaded = LoadedModel(model=model, version=version, loaded_at=time.time())
        if previous is not None and self.config.release_memory:
            try:
                self._replaced = weakref.ref(previous.model)
            except TypeError:  # a model type without weak references (a test double): nothing to wait for
                self._replaced = None
        self._swaps += 1
        if self._on_swap is not None:
            self._on_swap(version)

    async def refresh(self) -> bool:
        """Look at the registry once; load, smoke-test and swap in a newly promoted version. True when swapped."""
        if self._registry is None or self._refresh_lock is None:
            return False
        async with self._refresh_lock:
            await self._release_replaced()
            # Which version only: its folder is fetched (from the bucket, on another host) by the loader below.
            wanted = await asyncio.to_thread(self._registry.current, WORLD_MODEL, local=False)
            if wanted is None:
                return False
            # Not a local of the old LoadedModel: one would keep it alive past the swap below.
            if self.model_version == wanted.version:
                return False
            failed = self._failed.get(wanted.version)
            if failed is not None and time.monotonic() - failed[1] < self.config.retry_failed_s:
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
            await self._release_replaced()  # at once when no pass holds the old model, else at a later refresh
            return True

    async def _release_replaced(self) -> None:
        """Once the model a swap replaced is freed, hand the heap back to the OS (on the loader thread, so the
        event loop never waits for it). Without a cycle collection: the model is freed by its last reference, and a
        full collection would hold the GIL that requests need."""
        replaced = self._replaced
        if replaced is None or replaced() is not None:
            return
        self._replaced = None
        await asyncio.get_running_loop().run_in_executor(self._loader_pool, release_memory)

    def _load_and_check(self, version: ModelVersion) -> ServableModel:
        # The first load runs at the loop's priority: nothing is served yet, and on a busy host (pwm run simulates
        # its bootstrap drives meanwhile) a niced ONNX export kept /readyz unready for ~45 s instead of ~10 s.
        # Hot swaps run below the event loop so that requests to the model being served keep their share.
        if self._loaded is not None and not self._loader_niced:
            lower_thread_priority(self.config.batching.niceness)
            self._loader_niced = True
        local = self._registry.local(version) if self._registry is not None else version
        return load_and_check(self._loader, local)

    def refresh_soon(self) -> None:
        """Look at the registry now rather than at the next poll (after a promotion through this server)."""
        if self._refresh_lock is None:
            return
        task = asyncio.get_running_loop().create_task(self.refresh(), name="pwm-model-refresh")
        self._background.add(task)
        task.add_done_callback(self._background.discard)

    async def _watch(self) -> None:
        while True:
            await asyncio.sleep(self.config.poll_s)
            try:
                await self.refresh()
            except Exception as exc:  # the DB may be away for a while; keep serving and keep looking
                log.warning("model watch: %s", exc)

    # -- sampling -------------------------------------------------------------------------------------------

    def check(self, n: int, temperature: float) -> None:
        """Refuse arguments out of range before a request is queued."""
        cap = self.config.max_samples
        if not 1 <= n <= cap:
            raise InvalidRequestError(f"n must be between 1 and {cap}, got {n}")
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
        request = SampleRequest(
            state=state,
            n=n,
            temperature=float(temperature),
            seed=int(seed) if seed is not None else secrets.randbits(31),
            keep_observed=bool(keep_observed),
        )
        return await self._batcher.submit(request, deadline_s)
