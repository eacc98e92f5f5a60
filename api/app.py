"""The FastAPI application: builds the services once in its lifespan, mounts the v1 routes and the probes.

>>> app = create_app(load_settings())                    # doctest: +SKIP
>>> uvicorn.run(app, host="127.0.0.1", port=8000)        # doctest: +SKIP
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from functools import partial
from typing import Any

from fastapi import FastAPI
from pydantic import BaseModel
from sqlalchemy import Engine, text

from api.dashboard import router as dashboard
from api.deps import Services
from api.metrics import ApiMetrics, RequestTimer
from api.middleware import AllowedMethods, HeadAsGet, ReadGuard
from api.problems import PROBLEM_JSON, Problem, install_problem_handlers
from api.readiness import DatabaseMonitor
from api.routes import health, logs, models, replay, sample, training, where_next
from service.assembly import build_log_intake, build_sampling_service
from service.ingestion import sample_geometry
from service.runtime import open_runtime
from service.serving import SamplingService
from service.settings import Settings

log = logging.getLogger(__name__)

DESCRIPTION = """\
Predictive world models for mobile robots. Post a partially observed bird's-eye-view (BEV) road state and get
N sampled complete worlds back; upload MCAP drive logs that the service learns from continually.

States are in probability space: road probability in [0, 1] (0.5 or NaN where nothing was seen), squashed lidar
intensity in [0, 1]. Arrays travel as `.npy` (base64 in JSON, or raw with `application/x-npy`). Errors are RFC 9457
`application/problem+json`. When `PWM_API_KEY` is set, mutating calls need `Authorization: Bearer <key>` or
`X-API-Key: <key>`; probes and metrics stay open, and so do reads unless `api.protect_reads` is set (then
every route but `/healthz` and `/readyz` needs the key). Sampling is bounded: a full queue answers 503 with
`Retry-After`, a request past its deadline 504, a body above the size limit 413.
"""


def create_app(settings: Settings, *, serving: SamplingService | None = None) -> FastAPI:
    """The pwm API. ``serving`` replaces the sampling service built from settings (benchmarks toggle batching)."""
    metrics = ApiMetrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # The composition root builds this process's one engine, migrates once, and opens buffer, queue and
        # registry over it; a buffer that cannot be opened leaves the rest serving (its routes answer 503).
        runtime = open_runtime(settings, buffer_optional=True)
        database = DatabaseMonitor(partial(_ping, runtime.engine), settings.api.readiness_interval_s)
        try:
            sampling = serving if serving is not None else build_sampling_service(runtime)
            sampling.observe(
                on_batch=metrics.observe_batch, on_swap=lambda v: metrics.observe_swap(v.version, v.preset)
            )
            metrics.watch_sampling(sampling.counters)
            app.state.services = Services(
                runtime=runtime,
                intake=build_log_intake(runtime),
                sampling=sampling,
                metrics=metrics,
                database=database,
            )
            database.start()
            await sampling.start()
            where = settings.resolved_database_url.split("@")[-1]
            log.info("pwm api ready on %s (model %s)", where, sampling.model_version or "none")
            try:
                yield
            finally:
                await sampling.stop()
        finally:
            database.stop()  # before the engine it pings is disposed
            app.state.services = None
            runtime.close()

    app = FastAPI(
        title="pwm",
        summary="Sampled complete road worlds from partial lidar bird's-eye views",
        description=DESCRIPTION,
        version="1",
        lifespan=lifespan,
    )
    app.state.services = None
    install_problem_handlers(app, on_disconnect=metrics.observe_disconnect)
    # Last added runs first: the timer sees every answer, HEAD becomes GET before the key guard and the routes;
    # behind the guard, OPTIONS and the Allow of a 405 list every method of the path.
    app.add_middleware(AllowedMethods)
    app.add_middleware(
        ReadGuard,
        api_key=settings.api.api_key,
        protect_reads=settings.api.protect_reads,
        # The dashboard's pages and assets hold no data: they stay open, their API calls carry the key.
        open_paths=dashboard.PUBLIC_PATHS,
        open_prefixes=(dashboard.STATIC_PREFIX,),
    )
    app.add_middleware(HeadAsGet)
    app.add_middleware(RequestTimer, metrics=metrics)
    app.include_router(health.router)
    app.include_router(sample.build_router(settings.api.max_samples_per_request, sample_geometry(settings)))
    app.include_router(logs.router)
    app.include_router(replay.router)
    app.include_router(models.router)
    app.include_router(training.router)
    app.include_router(where_next.router)
    dashboard.install(app)
    _document(app, settings.api.max_samples_per_request)
    return app


def _ping(engine: Engine) -> None:
    with engine.connect() as conn:
        conn.execute(text("SELECT 1"))


def _document(app: FastAPI, max_samples: int) -> None:
    """Add what FastAPI cannot infer: the problem schema and the hand-parsed request bodies' schemas."""

    generated = app.openapi  # FastAPI's own schema of the routes and the app's title, summary and version

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = generated()
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        documented: tuple[type[BaseModel], ...] = (Problem, *sample.documented_models(max_samples))
        for model in documented:
            body = model.model_json_schema(ref_template="#/components/schemas/{model}")
            for name, definition in body.pop("$defs", {}).items():
                components.setdefault(name, definition)
            components[model.__name__] = body
        _validation_errors_are_problems(schema)
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


def _validation_errors_are_problems(schema: dict[str, Any]) -> None:
    """FastAPI documents its 422 as ``application/json`` HTTPValidationError; the answer actually sent is an
    ``application/problem+json`` Problem (``api.problems``), so say that."""
    problem = {PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/Problem"}}}
    for operations in schema.get("paths", {}).values():
        for operation in operations.values():
            invalid = operation.get("responses", {}).get("422") if isinstance(operation, dict) else None
            if invalid is not None:
                invalid["content"] = problem
                invalid["description"] = "Request validation failed (RFC 9457 problem)"
    components = schema.get("components", {}).get("schemas", {})
    for unused in ("HTTPValidationError", "ValidationError"):
        components.pop(unused, None)
