"""The FastAPI application: builds the services once in its lifespan, mounts the v1 routes and the probes.

>>> app = create_app(load_settings())                    # doctest: +SKIP
>>> uvicorn.run(app, host="127.0.0.1", port=8000)        # doctest: +SKIP
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic import BaseModel

from api.deps import Services
from api.metrics import ApiMetrics, RequestTimer
from api.problems import Problem, install_problem_handlers
from api.routes import health, logs, models, replay, sample, training
from replay.db import make_engine, session_factory
from replay.migrate import upgrade
from service.jobs import JobQueue
from service.registry import ModelRegistry
from service.runtime import open_buffer
from service.serving import SamplingService
from service.settings import Settings
from service.uploads import LogIntake, UploadStore

log = logging.getLogger(__name__)

DESCRIPTION = """\
Predictive world models for mobile robots. Post a partially observed bird's-eye-view (BEV) road state and get
N sampled complete worlds back; upload MCAP drive logs that the service learns from continually.

States are in probability space: road probability in [0, 1] (0.5 or NaN where nothing was seen), squashed lidar
intensity in [0, 1]. Arrays travel as `.npy` (base64 in JSON, or raw with `application/x-npy`). Errors are RFC 9457
`application/problem+json`. When `PWM_API_KEY` is set, mutating calls need `Authorization: Bearer <key>` or
`X-API-Key: <key>`; probes and metrics stay open.
"""


def _open_buffer(settings: Settings, engine: Any) -> tuple[Any | None, str | None]:
    """The replay buffer over the app's engine; (None, reason) when it cannot be opened, so the rest serves."""
    try:
        buffer = open_buffer(settings, engine)
    except Exception as exc:  # a broken blob folder must not take sampling down with it
        log.error("replay buffer unavailable: %s", exc)
        return None, f"the replay buffer could not be opened: {exc}"
    return buffer, None


def _sampling_service(settings: Settings, registry: ModelRegistry) -> SamplingService:
    api = settings.api
    return SamplingService(
        registry,
        max_samples=api.max_samples_per_request,
        max_batch_samples=api.max_batch_size,
        max_wait_s=api.max_batch_wait_ms / 1000.0,
        poll_s=api.model_poll_s,
        num_threads=settings.threads.api,
    )


def create_app(settings: Settings, *, serving: SamplingService | None = None) -> FastAPI:
    """The pwm API. ``serving`` replaces the sampling service built from settings (benchmarks toggle batching)."""
    metrics = ApiMetrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        url = settings.resolved_database_url
        engine = make_engine(url)
        upgrade(engine)
        factory = session_factory(engine)
        registry = ModelRegistry(factory)
        jobs = JobQueue(factory)
        buffer, buffer_error = _open_buffer(settings, engine)
        intake = None
        if buffer is not None:
            store = UploadStore(
                settings.upload_dir,
                settings.api.max_upload_bytes,
                max_chunk_bytes=settings.perception.max_chunk_bytes,
                max_compression_ratio=settings.perception.max_compression_ratio,
            )
            intake = LogIntake(store, buffer, jobs, factory)
        sampling = serving if serving is not None else _sampling_service(settings, registry)
        sampling.observe(on_batch=metrics.observe_batch, on_swap=lambda v: metrics.observe_swap(v.version, v.preset))
        app.state.services = Services(
            settings=settings,
            engine=engine,
            factory=factory,
            registry=registry,
            jobs=jobs,
            buffer=buffer,
            intake=intake,
            sampling=sampling,
            metrics=metrics,
            buffer_error=buffer_error,
        )
        await sampling.start()
        log.info("pwm api ready on %s (model %s)", url.split("@")[-1], sampling.model_version or "none")
        try:
            yield
        finally:
            await sampling.stop()
            app.state.services = None
            if buffer is not None:
                buffer.close()
            engine.dispose()

    app = FastAPI(
        title="pwm",
        summary="Sampled complete road worlds from partial lidar bird's-eye views",
        description=DESCRIPTION,
        version="1",
        lifespan=lifespan,
    )
    app.state.services = None
    install_problem_handlers(app)
    app.add_middleware(RequestTimer, metrics=metrics)
    app.include_router(health.router)
    app.include_router(sample.build_router(settings.api.max_samples_per_request))
    app.include_router(logs.router)
    app.include_router(replay.router)
    app.include_router(models.router)
    app.include_router(training.router)
    _document(app, settings.api.max_samples_per_request)
    return app


def _document(app: FastAPI, max_samples: int) -> None:
    """Add what FastAPI cannot infer: the problem schema and the hand-parsed request bodies' schemas."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = get_openapi(
            title=app.title,
            version=app.version,
            summary=app.summary,
            description=app.description,
            routes=app.routes,
        )
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        documented: tuple[type[BaseModel], ...] = (Problem, *sample.documented_models(max_samples))
        for model in documented:
            body = model.model_json_schema(ref_template="#/components/schemas/{model}")
            for name, definition in body.pop("$defs", {}).items():
                components.setdefault(name, definition)
            components[model.__name__] = body
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
