"""Probes and metrics: liveness without I/O, readiness (database and model), Prometheus text. Always open."""

from __future__ import annotations

import asyncio
import logging

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response

from api.deps import ServicesDep
from api.metrics import METRICS_MEDIA_TYPE, read_snapshot
from api.problems import problem_response, problem_responses
from api.schemas import Liveness, Readiness

log = logging.getLogger(__name__)
router = APIRouter(tags=["health"])


@router.get("/healthz", summary="Liveness: the process answers (no I/O)", response_model=Liveness)
async def healthz() -> Liveness:
    return Liveness(status="ok")


@router.get(
    "/readyz",
    summary="Readiness: the database answered within seconds and a world model is loaded",
    response_model=Readiness,
    responses=problem_responses(503),
)
async def readyz(request: Request, services: ServicesDep) -> Response:
    # The database's last answer, from the API's monitor thread: no I/O here (api/readiness.py says why).
    reasons: list[str] = [reason] if (reason := services.database.unready_reason()) else []
    version = services.sampling.model_version
    if version is None:
        last = services.sampling.status().last_error
        reasons.append("no world model loaded" + (f" ({last})" if last else ": train or promote one"))
    if reasons:
        return problem_response(
            request, 503, "not-ready", "Not ready", "; ".join(reasons), headers={"Retry-After": "5"}, reasons=reasons
        )
    assert version is not None
    return JSONResponse(Readiness(status="ready", model_version=version).model_dump())


@router.get(
    "/metrics",
    summary="Prometheus metrics",
    response_class=Response,
    responses={200: {"content": {METRICS_MEDIA_TYPE: {"schema": {"type": "string"}}}}},
)
async def metrics(services: ServicesDep) -> Response:
    def gather() -> None:
        services.metrics.apply(read_snapshot(services.jobs, services.buffer))

    try:
        await asyncio.wait_for(asyncio.to_thread(gather), timeout=5.0)
    except Exception as exc:  # a scrape never fails because the database is slow: stale gauges, fresh counters
        log.warning("metrics: could not read the database: %s", exc)
    return Response(services.metrics.render(), media_type=METRICS_MEDIA_TYPE)
