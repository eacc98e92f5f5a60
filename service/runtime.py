"""One place that turns settings into the long-lived objects a process works with.

The API server, the worker and the CLI commands all need the same engine, replay buffer, job queue and model
registry; building them here keeps the wiring (and the migration on start) identical everywhere.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from replay.db import make_engine, session_factory
from service.jobs import JobQueue
from service.registry import ModelRegistry
from service.settings import Settings

if TYPE_CHECKING:
    from replay.buffer import ReplayBuffer

log = logging.getLogger(__name__)


def open_buffer(settings: Settings, engine: Engine | None = None) -> ReplayBuffer:
    """The replay buffer the settings describe; opening it applies pending migrations."""
    from replay.buffer import ReplayBuffer  # lazy: keeps `pwm --help` from importing the whole stack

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
    )


@dataclass
class Runtime:
    """The shared objects of one process. Close it to release the database connections."""

    settings: Settings
    engine: Engine
    factory: sessionmaker[Session]
    buffer: ReplayBuffer
    queue: JobQueue
    registry: ModelRegistry

    def close(self) -> None:
        close = getattr(self.buffer, "close", None)
        if callable(close):
            close()
        self.engine.dispose()


def open_runtime(settings: Settings) -> Runtime:
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    buffer = open_buffer(settings)  # migrates first, so the queue and registry find their tables
    engine = make_engine(settings.resolved_database_url)
    factory = session_factory(engine)
    return Runtime(
        settings=settings,
        engine=engine,
        factory=factory,
        buffer=buffer,
        queue=JobQueue(factory),
        registry=ModelRegistry(factory),
    )
