"""The one place that opens things: the engine, the replay buffer (and its blob store), the job queue and the
model registry of a process.

Every process (the API server, a worker, a CLI command) opens its objects here, so the wiring is the same
everywhere: one SQLAlchemy engine per process, the migrations applied once when it starts, the replay buffer, job
queue and model registry over that engine, and one ``close`` that releases it all. Opening also removes the
``.part`` files killed uploads left (``service.upload_parts``, older than ``upload_part_grace_s`` only). Every
other function takes what it needs as an argument; nothing else opens a buffer or a registry "if not given".
What a process builds on top of a runtime (the worker, the API's sampler and upload intake) is assembled in
``service.assembly``.

>>> with open_runtime(load_settings()) as rt:            # doctest: +SKIP
...     print(rt.buffer.stats().samples, rt.registry.current("world-model"))

Library objects keep their own configs; the ``get_X(settings)`` factories next to their service module
(``service.ingestion.get_ingest_config``, ``service.training.get_train_recipe``) translate settings into them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING

from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from replay.db import make_engine, session_factory
from replay.migrate import upgrade
from service.errors import ServiceError
from service.jobs import JobQueue
from service.model_folders import ModelFolders
from service.registry import ModelRegistry
from service.settings import Settings
from storage import ObjectStore, open_store

if TYPE_CHECKING:  # lazy at run time: keeps `pwm --help` from importing the whole stack
    from replay.buffer import ReplayBuffer

log = logging.getLogger(__name__)


class BufferUnavailableError(ServiceError, RuntimeError):
    """The replay buffer could not be opened (the rest of the runtime still works)."""


def open_engine(settings: Settings) -> Engine:
    """The process's engine over the settings' database (its folder created for SQLite)."""
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    return make_engine(settings.resolved_database_url)


def get_store(settings: Settings) -> ObjectStore:
    """The object store the settings name: the data folder when ``storage.url`` is empty (blobs in
    ``data_dir/blobs`` as ever), else the bucket, through ``storage.endpoint_url`` with the credentials given.
    Each kind of bytes lives below its own prefix of it (``blobs/``, ``uploads/``...)."""
    s = settings.storage
    secret = s.secret_access_key.get_secret_value() if s.secret_access_key is not None else None
    return open_store(
        s.url,
        local_root=settings.data_dir,
        endpoint_url=s.endpoint_url,
        access_key_id=s.access_key_id,
        secret_access_key=secret,
        region=s.region,
    )


def get_blob_store(settings: Settings) -> ObjectStore:
    """Where the replay buffer's blobs live: ``blobs/`` of :func:`get_store` (``settings.blob_dir`` locally)."""
    return get_store(settings).child("blobs")


def get_shared_store(settings: Settings) -> ObjectStore | None:
    """The store hosts share when ``storage.url`` names one (uploads and model folders then travel through it:
    ``service.uploads``, ``service.model_folders``); None for the embedded default, where they stay in the data
    folder as they always were."""
    return get_store(settings) if settings.storage.url else None


def get_model_folders(settings: Settings, store: ObjectStore | None) -> ModelFolders | None:
    """Registered model folders through ``store`` (None without one), cached in this host's checkpoint folder;
    shipped base versions are made from the package here."""
    if store is None:
        return None
    from service.base_models import materialise_shipped

    return ModelFolders(store, settings.checkpoint_dir, partial(materialise_shipped, settings))


def open_buffer(settings: Settings, engine: Engine | None = None, *, migrate: bool = True) -> ReplayBuffer:
    """The replay buffer the settings describe, over ``engine`` (or an engine of its own, which it disposes on
    close: for a one-shot command that needs nothing else). Opening it applies pending migrations unless
    ``migrate`` is False (the caller has already run them on ``engine``)."""
    from replay.buffer import BufferConfig, ReplayBuffer

    r = settings.replay
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    return ReplayBuffer(
        engine if engine is not None else settings.resolved_database_url,
        get_blob_store(settings),
        BufferConfig(
            capacity_samples=r.capacity_samples,
            capacity_bytes=r.capacity_bytes,
            eviction=r.eviction,
            val_fraction=r.val_fraction,
            seed=r.seed,
        ),
        migrate=migrate,
    )


def open_scratch_buffer(folder: Path) -> ReplayBuffer:
    """A throw-away buffer in ``folder`` (a SQLite file and a blob folder of its own; every state in one split,
    ``val_fraction`` 0), for a held-out log scored outside the training buffer. The caller closes it."""
    from replay.buffer import BufferConfig, ReplayBuffer

    return ReplayBuffer(f"sqlite:///{folder / 'evaluate.db'}", folder / "blobs", BufferConfig(val_fraction=0.0))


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
    uploads: ObjectStore | None = None  # the shared store's uploads/ when hosts share a bucket (service.uploads)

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


def open_runtime(settings: Settings, *, buffer_optional: bool = False, with_buffer: bool = True) -> Runtime:
    """Build a process's runtime: one engine, the migrations run once, then the buffer, queue and registry over it.

    ``buffer_optional``: a buffer that cannot be opened (a broken blob folder) is logged and recorded in
    ``replay_error`` instead of raised, so the API keeps serving what needs no buffer. ``with_buffer`` False: a
    command that needs only the registry (``pwm sample``, ``pwm predict``) opens no buffer and sweeps no uploads.
    """
    engine = open_engine(settings)
    try:
        upgrade(engine)  # once, before anything touches a table; the buffer opened below does not check again
        factory = session_factory(engine)
        replay: ReplayBuffer | None = None
        replay_error: str | None = None
        try:
            if with_buffer:
                replay = open_buffer(settings, engine, migrate=False)
            else:
                replay_error = "this command opened no replay buffer"
        except Exception as exc:
            if not buffer_optional:
                raise
            log.error("replay buffer unavailable: %s", exc)
            replay_error = f"the replay buffer could not be opened: {exc}"
    except BaseException:
        engine.dispose()
        raise
    if with_buffer:
        _sweep_uploads(settings)
    shared = get_shared_store(settings)
    return Runtime(
        settings=settings,
        engine=engine,
        factory=factory,
        queue=JobQueue(factory),
        registry=ModelRegistry(factory, get_model_folders(settings, shared)),
        replay=replay,
        replay_error=replay_error,
        uploads=shared.child("uploads") if shared is not None else None,
    )


def _sweep_uploads(settings: Settings) -> None:
    """Remove what killed uploads left behind, by age only (a concurrent upload's file is younger than the grace
    period). A failure here must not keep the process from starting."""
    from service.upload_parts import sweep_stale_parts

    try:
        sweep_stale_parts(settings.upload_dir, settings.upload_part_grace_s)
    except OSError as exc:
        log.warning("could not sweep stale uploads in %s: %s", settings.upload_dir, exc)
