"""``POST /v1/sample``: a partial BEV in, N sampled complete worlds out, as JSON, raw ``.npy`` or a PNG sheet.

The body is parsed by hand because one path accepts two media types: JSON (validated by the same pydantic
model that documents it) and ``application/x-npy`` (the options then come as query parameters). It is read
under ``api.max_sample_body_bytes`` (``api.limits``), and JSON nesting is bounded before parsing.

Each request has a deadline (``api.sample_deadline_s``, lowered by the ``deadline_s`` query parameter or the
``X-Deadline-S`` header): past it a 504. While a request waits for its samples the route watches the
connection; when the client goes away its queued work is cancelled before it reaches the model. With
``api.rate_limit_per_key`` set, a client past its rate gets 429 before its body is read (``api.rate_limit``).
"""

import asyncio
import json
import math
import time
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from numpy.typing import NDArray
from pydantic import BaseModel, ValidationError
from starlette.requests import ClientDisconnect

from api.deps import ApiKeyDep, Services, ServicesDep
from api.limits import check_json_depth, read_body
from api.npy import NPY_MEDIA_TYPE, decode_b64_npy, decode_npy, encode_b64_npy, encode_npy
from api.problems import ApiProblem, problem_responses
from api.rate_limit import TokenBucketLimiter, enforce, get_rate_limiter
from api.schemas import (
    SEED_MAX,
    TEMPERATURE_MAX,
    NamedChannels,
    SampleRequestBase,
    SampleResponse,
    sample_request_model,
)
from perception.geometry import SampleGeometry
from perception.grid import N_CHANNELS
from perception.render import contact_sheet, png_bytes
from service.errors import DeadlineExceededError
from service.serving import SampleResult
from service.wire_state import partial_state, stacked_state
from worldmodel.uncertainty import calibrated_probability, cell_uncertainty

PNG_MEDIA_TYPE = "image/png"
DEADLINE_HEADER = "X-Deadline-S"
_request_models: dict[int, type[SampleRequestBase]] = {}


def documented_models(max_samples: int) -> tuple[type[BaseModel], ...]:
    """Schemas referenced by the hand-written OpenAPI request body of the route built for ``max_samples``."""
    return (_request_models[max_samples], NamedChannels)


def max_state_elements(geometry: SampleGeometry) -> int:
    """The most array elements a posted state may hold: a full (6, H, W) state of the configured geometry's grid
    (decoding refuses anything larger before allocating it; the model checks the exact shape)."""
    return N_CHANNELS * geometry.grid_size * geometry.grid_size


def _decode_state(state: str | NamedChannels, limit: int) -> NDArray[np.float32]:
    if isinstance(state, str):
        return stacked_state(decode_b64_npy(state, limit, 3, "state"))
    road = decode_b64_npy(state.road, limit, 2, "road")
    intensity = decode_b64_npy(state.intensity, limit, 2, "intensity") if state.intensity else None
    observed = decode_b64_npy(state.observed, limit, 2, "observed") if state.observed else None
    return partial_state(road, intensity, observed)


def _decode_stack(data: bytes, limit: int) -> NDArray[np.float32]:
    return stacked_state(decode_npy(data, limit, 3, "state"))


def _parse_json(model: type[SampleRequestBase], body: bytes) -> SampleRequestBase:
    """Depth check, parse and strict validation of a JSON body (CPU work: called off the event loop)."""
    check_json_depth(body)
    try:
        data = json.loads(body)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ApiProblem(422, "invalid-json", "Invalid JSON", f"the body is not JSON: {exc}") from None
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        errors = [{**e, "loc": ("body", *e.get("loc", ()))} for e in exc.errors(include_url=False)]
        for e in errors:
            e.pop("ctx", None)
        raise RequestValidationError(errors) from None


def _deadline_s(request: Request, configured: float, query: float | None) -> float:
    """The request's deadline: the configured one, lowered by the query parameter or the header (never raised)."""
    deadline = configured if query is None else min(configured, query)
    raw = request.headers.get(DEADLINE_HEADER)
    if raw is not None:
        try:
            header = float(raw)
        except ValueError:
            header = math.nan
        if not (math.isfinite(header) and header > 0):
            raise ApiProblem(
                422, "invalid-deadline", "Invalid deadline", f"{DEADLINE_HEADER} must be positive seconds, not {raw!r}"
            )
        deadline = min(deadline, header)
    return deadline


async def _until_disconnected(request: Request) -> None:
    """Returns when the client closes the connection (the body was read already, so only that can arrive)."""
    while True:
        message = await request.receive()
        if message["type"] == "http.disconnect":
            return


async def _sample_unless_gone(
    request: Request, services: Services, state: NDArray[np.float32], options: SampleRequestBase, deadline_s: float
) -> SampleResult:
    """Wait for the samples, racing the connection: a client that disconnects has its queued work cancelled
    (the batcher never passes it to the model) and the request ends as a ``ClientDisconnect``."""
    count = int(getattr(options, "n"))  # noqa: B009 - n is added by the factory-built model
    work = asyncio.ensure_future(
        services.sampling.sample(
            state,
            count,
            temperature=options.temperature,
            seed=options.seed,
            keep_observed=options.keep_observed,
            deadline_s=deadline_s,
        )
    )
    gone = asyncio.ensure_future(_until_disconnected(request))
    try:
        await asyncio.wait({work, gone}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in (work, gone):
            if not task.done():
                task.cancel()
    if work.cancelled() or not work.done():
        raise ClientDisconnect()
    return work.result()


def _wants(request: Request) -> str:
    """The response media type from ``Accept``: JSON unless the client asks for .npy or PNG (first listed wins)."""
    accept = request.headers.get("accept", "")
    for part in accept.split(","):
        media = part.split(";")[0].strip().lower()
        if media in (NPY_MEDIA_TYPE, PNG_MEDIA_TYPE, "application/json"):
            return media
        if media in ("*/*", "application/*"):
            return "application/json"
    if accept.strip() and "json" not in accept:
        raise ApiProblem(406, "not-acceptable", "Not acceptable", f"cannot answer with {accept!r}")
    return "application/json"


async def _parse(
    request: Request,
    request_model: type[SampleRequestBase],
    state_limit: int,
    query: tuple[int | None, float, int | None, bool],
    body_limit: int,
) -> tuple[SampleRequestBase, NDArray[np.float32]]:
    """The validated options and the (6, H, W) state, from either media type; ``query`` holds the x-npy options
    (n, temperature, seed, uncertainty) and ``state_limit`` the most elements a state may hold."""
    media = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if media not in (NPY_MEDIA_TYPE, "application/json", ""):
        raise ApiProblem(
            415,
            "unsupported-media-type",
            "Unsupported media type",
            f"send application/json or {NPY_MEDIA_TYPE}, not {media!r}",
        )
    body = await read_body(request, body_limit)
    if media == NPY_MEDIA_TYPE:
        # The options come from the query; the state is the body itself (no detour through base64).
        n, temperature, seed, uncertainty = query
        fields: dict[str, Any] = {"state": "", "temperature": temperature, "uncertainty": uncertainty}
        if n is not None:
            fields["n"] = n
        if seed is not None:
            fields["seed"] = seed
        try:
            options = request_model.model_validate(fields)
        except ValidationError as exc:
            raise RequestValidationError(exc.errors(include_url=False, include_context=False)) from None
        return options, await asyncio.to_thread(_decode_stack, body, state_limit)
    options = await asyncio.to_thread(_parse_json, request_model, body)
    # Decoding and validating arrays is CPU work: off the event loop, so probes stay fast under load.
    return options, await asyncio.to_thread(_decode_state, options.state, state_limit)


def _uncertainty_fields(result: SampleResult) -> dict[str, Any]:
    """The per-cell uncertainty of the samples (``worldmodel.uncertainty``), as the response's base64 fields."""
    cells = cell_uncertainty(result.samples[:, 0])
    probability = calibrated_probability(cells.mean, result.road_temperature)
    return {
        "std": encode_b64_npy(cells.std.astype(np.float16)),
        "entropy": encode_b64_npy(cells.entropy.astype(np.float16)),
        "road_probability": encode_b64_npy(probability.astype(np.float16)),
        "road_temperature": result.road_temperature,
    }


async def _respond(
    wants: str, state: NDArray[np.float32], result: SampleResult, started: float, uncertainty: bool
) -> Response:
    """The samples as float16 in the media type the client asked for, with the provenance headers; with
    ``uncertainty``, the JSON answer carries the per-cell uncertainty too."""
    samples16 = np.clip(result.samples, 0.0, 1.0).astype(np.float16)
    elapsed_ms = (time.perf_counter() - started) * 1000.0
    headers = {
        "X-Model-Version": result.model_version,
        "X-Seed": str(result.seed),
        "X-Elapsed-Ms": f"{elapsed_ms:.2f}",
        "X-Batch-Samples": str(result.batch_samples),
    }
    if wants == NPY_MEDIA_TYPE:
        payload = await asyncio.to_thread(encode_npy, samples16)
        return Response(payload, media_type=NPY_MEDIA_TYPE, headers=headers)
    if wants == PNG_MEDIA_TYPE:
        picture = await asyncio.to_thread(lambda: png_bytes(contact_sheet(state, samples16)))
        return Response(picture, media_type=PNG_MEDIA_TYPE, headers=headers)
    extra = await asyncio.to_thread(_uncertainty_fields, result) if uncertainty else {}
    answer = SampleResponse(
        model_version=result.model_version,
        shape=list(samples16.shape),
        samples=await asyncio.to_thread(encode_b64_npy, samples16),
        seed=result.seed,
        elapsed_ms=elapsed_ms,
        batch_samples=result.batch_samples,
        **extra,
    )
    # Unrequested uncertainty fields stay out, so the default answer is the one clients have always had.
    return JSONResponse(answer.model_dump(mode="json", exclude_none=True), headers=headers)


_DESCRIPTION = (
    "JSON in (base64 .npy state) or `application/x-npy` in (options as query parameters). "
    "JSON out by default; `Accept: application/x-npy` returns the float16 samples array (n, 2, H, W) raw "
    "with the model version in `X-Model-Version`; `Accept: image/png` returns a picture of the input "
    "and the samples. Concurrent requests are merged into batched forward passes. The queue is bounded "
    "in samples (503 with `Retry-After` when full); a request past its deadline gets 504 and its work "
    "is dropped; bodies above the size limit get 413 before they are read. With a per-client rate limit "
    "set (`api.rate_limit_per_key`), a client past it gets 429 with `Retry-After`. `uncertainty=true` (body "
    "field, or query parameter for x-npy bodies) adds per-cell `std`, `entropy` and the calibrated "
    "`road_probability` to the JSON answer (406 for the other answers)."
)


def _binary() -> dict[str, Any]:
    return {"schema": {"type": "string", "format": "binary"}}


def _openapi_extra() -> dict[str, Any]:
    """The request body written out: the body is parsed by hand (two media types), so FastAPI cannot infer it.
    Fresh per router, as FastAPI merges it into each app's schema."""
    return {
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {"schema": {"$ref": "#/components/schemas/SampleRequest"}},
                NPY_MEDIA_TYPE: _binary(),
            },
        }
    }


def _deadline_query() -> Any:
    return Query(
        gt=0,
        le=3600,
        description=f"seconds this request may take, queue included (lowers the server's deadline; also "
        f"the {DEADLINE_HEADER} header); past it: 504",
    )


def build_router(max_samples: int, geometry: SampleGeometry) -> APIRouter:
    """The sampling route with ``n`` bounded by the configured cap (so OpenAPI documents the real range) and
    states bounded by the configured geometry (:func:`max_state_elements`)."""
    state_limit = max_state_elements(geometry)
    request_model = sample_request_model(max_samples)
    _request_models[max_samples] = request_model
    router = APIRouter(tags=["sampling"])
    # Built on the first request from the app's settings (the router is built per app, before its services).
    limiters: list[TokenBucketLimiter | None] = []

    def _limiter(services: Services) -> TokenBucketLimiter | None:
        if not limiters:
            limiters.append(get_rate_limiter(services.settings.api))
        return limiters[0]

    @router.post(
        "/v1/sample",
        summary="Sample complete worlds for a partial BEV state",
        description=_DESCRIPTION,
        response_model=SampleResponse,
        responses={
            200: {"content": {NPY_MEDIA_TYPE: _binary(), PNG_MEDIA_TYPE: _binary()}},
            **problem_responses(400, 401, 406, 413, 415, 422, 429, 503, 504),
        },
        openapi_extra=_openapi_extra(),
        dependencies=[ApiKeyDep],
    )
    async def sample(
        request: Request,
        services: ServicesDep,
        n: Annotated[
            int | None, Query(ge=1, le=max_samples, description=f"x-npy bodies only: samples, 1 to {max_samples}")
        ] = None,
        temperature: Annotated[
            float, Query(gt=0, le=TEMPERATURE_MAX, description="x-npy bodies only: sampling temperature")
        ] = 1.0,
        seed: Annotated[int | None, Query(ge=0, le=SEED_MAX, description="x-npy bodies only: random seed")] = None,
        uncertainty: Annotated[
            bool,
            Query(
                description="x-npy bodies only: add per-cell std, entropy and calibrated road probability to "
                "the JSON answer"
            ),
        ] = False,
        deadline_s: Annotated[float | None, _deadline_query()] = None,
    ) -> Response:
        started = time.perf_counter()
        api = services.settings.api
        enforce(_limiter(services), request, keyed=bool(api.api_key))
        wants = _wants(request)
        deadline = _deadline_s(request, api.sample_deadline_s, deadline_s)
        query = (n, temperature, seed, uncertainty)
        body, state = await _parse(request, request_model, state_limit, query, api.max_sample_body_bytes)
        if body.uncertainty and wants != "application/json":
            raise ApiProblem(
                406,
                "not-acceptable",
                "Not acceptable",
                f"uncertainty=true answers in JSON only (Accept: application/json), not {wants}",
            )
        count = int(getattr(body, "n"))  # noqa: B009 - n is added by the factory-built model
        remaining = deadline - (time.perf_counter() - started)
        if remaining <= 0:
            raise DeadlineExceededError(f"the {deadline:.3g} s deadline passed while the body was read")
        result = await _sample_unless_gone(request, services, state, body, remaining)
        services.metrics.samples_served.inc(count)
        services.metrics.sample_requests.labels(format=wants.split("/")[-1]).inc()
        return await _respond(wants, state, result, started, body.uncertainty)

    return router
