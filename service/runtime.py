"""The composition root: the one place that turns settings into the long-lived objects of a process.

Every process (the API server, a worker, a CLI command) builds its objects here, so the wiring is the same
everywhere: one SQLAlchemy engine per process, the migrations applied once when it starts, the replay buffer, job
queue and model registry over that engine, and one ``close`` that releases it all. Opening also removes the
``.part`` files killed uploads left (``service.upload_parts``, older than ``upload_part_grace_s`` only).

>>> with open_runtime(load_settings()) as rt:            # doctest: +SKIP
...     print(rt.buffer.stats().samples, rt.registry.current("world-model"))

Library objects keep their own configs; the ``get_X(settings)`` factories next to their service module
(``service.ingestion.get_ingest_config``, ``service.training.get_train_recipe``) translate settings into them.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING

from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from replay.db import make_engine, session_factory
from replay.migrate import upgrade
from service.errors import ServiceError
from service.jobs import JobQueue
from service.registry import ModelRegistry
from service.settings import Settings

if TYPE_CHECKING:  # lazy at run time: keeps `pwm --help` from importing the whole stack
    from replay.buffer import ReplayBuffer
    from service.serving import SamplingService
    from service.uploads import LogIntake
    from service.worker import Worker

log = logging.getLogger(__name__)


class BufferUnavailableError(ServiceError, RuntimeError):
    """The replay buffer could not be opened (the rest of the runtime still works)."""


def open_engine(settings: Settings) -> Engine:
    """The process's engine over the settings' database (its folder created for SQLite)."""
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    return make_engine(settings.resolved_database_url)


def open_buffer(settings: Settings, engine: Engine | None = None, *, migrate: bool = True) -> ReplayBuffer:
    """The replay buffer the settings describe, over ``engine`` (or an engine of its own, which it disposes on
    close: for a one-shot command that needs nothing else). Opening it applies pending migrations unless
    ``migrate`` is False (the caller has already run them on ``engine``)."""
    from replay.buffer import ReplayBuffer

    r = settings.replay
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    return ReplayBuffer(
        engine if engine is not None else settings.resolved_database_url,
        settings.blob_dir,
        capacity_samples=r.capacity_samples,
        capacity_bytes=r.capacity_bytes,
        eviction=r.eviction,
        val_fraction=r.val_fraction,
        seed=r.seed,
        migrate=migrate,
    )


@contextmanager
def open_registry(settings: Settings, registry: ModelRegistry | None = None) -> Iterator[ModelRegistry]:
    """``registry`` as it is when the caller has one (a process's ``runtime.registry``); otherwise a registry on
    an engine of its own, disposed afterwards, for a library-style call made without a runtime. That engine is
    migrated first, as ``open_runtime`` does: in a fresh data folder "no promoted model" is then the answer, not a
    missing-table error."""
    if registry is not None:
        yield registry
        return
    engine = open_engine(settings)
    try:
        upgrade(engine)
        yield ModelRegistry(session_factory(engine))
    finally:
        engine.dispose()


@dataclass
class Runtime:
    """The shared objects of one process, all over one engine. Close it (or use it as a context manager) to
    release the buffer and the database connections."""

    settings: Settings
    engine: Engine
    factory: sessionmaker[Session]
    queue: JobQueue
    registry: ModelRegistry
    replay: ReplayBuffer | None
    replay_error: str | None = None  # why ``replay`` is None

    @property
    def buffer(self) -> ReplayBuffer:
        """The replay buffer; raises :class:`BufferUnavailableError` when it could not be opened."""
        if self.replay is None:
            raise BufferUnavailableError(self.replay_error or "the replay buffer is not open")
        return self.replay

    def close(self) -> None:
        if self.replay is not None:
            self.replay.close()
        self.engine.dispose()

    def __enter__(self) -> Runtime:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_runtime(settings: Settings, *, buffer_optional: bool = False) -> Runtime:
    """Build a process's runtime: one engine, the migrations run once, then the buffer, queue and registry over it.

    ``buffer_optional``: a buffer that cannot be opened (a broken blob folder) is logged and recorded in
    ``replay_error`` instead of raised, so the API keeps serving what needs no buffer.
    """
    engine = open_engine(settings)
    try:
        upgrade(engine)  # once, before anything touches a table; the buffer opened below does not check again
        factory = session_factory(engine)
        replay: ReplayBuffer | None = None
        replay_error: str | None = None
        try:
            replay = open_buffer(settings, engine, migrate=False)
        except Exception as exc:
            if not buffer_optional:
                raise
            log.error("replay buffer unavailable: %s", exc)
            replay_error = f"the replay buffer could not be opened: {exc}"
    except BaseException:
        engine.dispose()
        raise
    _sweep_uploads(settings)
    return Runtime(
        settings=settings,
        engine=engine,
        factory=factory,
        queue=JobQueue(factory),
        registry=ModelRegistry(factory),
        replay=replay,
        replay_error=replay_error,
    )


def _sweep_uploads(settings: Settings) -> None:
    """Remove what killed uploads left behind, by age only (a concurrent upload's file is younger than the grace
    period). A failure here must not keep the process from starting."""
    from service.upload_parts import sweep_stale_parts

    try:
        sweep_stale_parts(settings.upload_dir, settings.upload_part_grace_s)
    except OSError as exc:
        log.warning("could not sweep stale uploads in %s: %s", settings.upload_dir, exc)


def build_sampling_service(runtime: Runtime) -> SamplingService:
    """The API's dynamic-batching sampler over the runtime's registry."""
    from service.serving import SamplingService, backend_loader, get_inference_config

    settings = runtime.settings
    api = settings.api
    return SamplingService(
        runtime.registry,
        loader=backend_loader(get_inference_config(settings, num_threads=settings.threads.api)),
        max_samples=api.max_samples_per_request,
        max_batch_samples=api.max_batch_size,
        max_wait_s=api.max_batch_wait_ms / 1000.0,
        poll_s=api.model_poll_s,
        num_threads=settings.threads.api,
        max_queued_samples=api.max_queued_samples,
        deadline_s=api.sample_deadline_s,
    )


def build_log_intake(runtime: Runtime) -> LogIntake | None:
    """Where uploaded logs go (stored, registered in the buffer, queued); None without a buffer."""
    from service.uploads import LogIntake, UploadStore

    if runtime.replay is None:
        return None
    settings = runtime.settings
    store = UploadStore(
        settings.upload_dir,
        settings.api.max_upload_bytes,
        max_chunk_bytes=settings.perception.max_chunk_bytes,
        max_compression_ratio=settings.perception.max_compression_ratio,
        max_log_ratio=settings.perception.max_log_ratio,
    )
    return LogIntake(store, runtime.replay, runtime.queue, runtime.factory)


def build_worker(
    settings: Settings, name: str | None = None, kinds: Sequence[str] | None = None, policy: bool = True
) -> tuple[Worker, Runtime]:
    """A worker with every job handler and (optionally) the continual-learning policy, over a fresh runtime that
    the caller closes."""
    from service.base_models import register_base_models
    from service.handlers import build_handlers
    from service.road_labeller import LabellerTrigger
    from service.scheduler import ContinualPolicy
    from service.threads import limit_torch_threads
    from service.worker import Worker

    runtime = open_runtime(settings)
    try:
        limit_torch_threads(settings.threads.worker)
        register_base_models(settings, runtime.registry)
        continual = ContinualPolicy(runtime.factory, runtime.queue, settings.scheduler)
        labeller = LabellerTrigger(runtime.buffer, runtime.registry, runtime.queue, settings)

        def tick() -> None:
            continual.tick()
            # The road labeller trains on labelled logs and re-labels after a promotion, as the data calls for it.
            labeller.tick()

        worker = Worker(
            settings, runtime.queue, build_handlers(runtime), name=name, kinds=kinds, policy=tick if policy else None
        )
    except BaseException:
        runtime.close()
        raise
    return worker, runtime
