"""``POST /v1/sample``: a partial BEV in, N sampled complete worlds out, as JSON, raw ``.npy`` or a PNG sheet.

The body is parsed by hand because one path accepts two media types: JSON (validated by the same pydantic
model that documents it) and ``application/x-npy`` (the options then come as query parameters).
"""

import asyncio
import json
import time
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from numpy.typing import NDArray
from pydantic import BaseModel, ValidationError

from api.deps import ApiKeyDep, ServicesDep
from api.npy import NPY_MEDIA_TYPE, decode_b64_npy, decode_npy, encode_b64_npy, encode_npy
from api.problems import ApiProblem, problem_responses
from api.schemas import (
    SEED_MAX,
    TEMPERATURE_MAX,
    NamedChannels,
    SampleRequestBase,
    SampleResponse,
    sample_request_model,
)
from perception.render import contact_sheet, png_bytes
from service.serving import SampleResult
from service.wire_state import partial_state, stacked_state

PNG_MEDIA_TYPE = "image/png"
_MAX_STATE_ELEMENTS = 6 * 512 * 512  # above any preset's grid; the model checks the exact size
_MAX_JSON_BYTES = 64 * 2**20
_request_models: dict[int, type[SampleRequestBase]] = {}


def documented_models(max_samples: int) -> tuple[type[BaseModel], ...]:
    """Schemas referenced by the hand-written OpenAPI request body of the route built for ``max_samples``."""
    return (_request_models[max_samples], NamedChannels)


def _decode_state(state: str | NamedChannels) -> NDArray[np.float32]:
    if isinstance(state, str):
        return stacked_state(decode_b64_npy(state, _MAX_STATE_ELEMENTS, 3, "state"))
    road = decode_b64_npy(state.road, _MAX_STATE_ELEMENTS, 2, "road")
    intensity = decode_b64_npy(state.intensity, _MAX_STATE_ELEMENTS, 2, "intensity") if state.intensity else None
    observed = decode_b64_npy(state.observed, _MAX_STATE_ELEMENTS, 2, "observed") if state.observed else None
    return partial_state(road, intensity, observed)


def _decode_stack(data: bytes) -> NDArray[np.float32]:
    return stacked_state(decode_npy(data, _MAX_STATE_ELEMENTS, 3, "state"))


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


def build_router(max_samples: int) -> APIRouter:
    """The sampling route with ``n`` bounded by the configured cap (so OpenAPI documents the real range)."""
    request_model = sample_request_model(max_samples)
    _request_models[max_samples] = request_model
    router = APIRouter(tags=["sampling"])

    async def _parse(
        request: Request, n: int | None, temperature: float, seed: int | None
    ) -> tuple[SampleRequestBase, NDArray[np.float32]]:
        """The validated options and the (6, H, W) state, from either media type."""
        media = request.headers.get("content-type", "").split(";")[0].strip().lower()
        body = await request.body()
        if media == NPY_MEDIA_TYPE:
            # The options come from the query; the state is the body itself (no detour through base64).
            fields: dict[str, Any] = {"state": "", "temperature": temperature}
            if n is not None:
                fields["n"] = n
            if seed is not None:
                fields["seed"] = seed
            try:
                options = request_model.model_validate(fields)
            except ValidationError as exc:
                raise RequestValidationError(exc.errors(include_url=False, include_context=False)) from None
            return options, await asyncio.to_thread(_decode_stack, body)
        if media not in ("application/json", ""):
            raise ApiProblem(
                415,
                "unsupported-media-type",
                "Unsupported media type",
                f"send application/json or {NPY_MEDIA_TYPE}, not {media!r}",
            )
        if len(body) > _MAX_JSON_BYTES:
            raise ApiProblem(413, "body-too-large", "Content too large", f"JSON body above {_MAX_JSON_BYTES} bytes")
        try:
            data = json.loads(body)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ApiProblem(422, "invalid-json", "Invalid JSON", f"the body is not JSON: {exc}") from None
        try:
            options = request_model.model_validate(data)
        except ValidationError as exc:
            errors = [{**e, "loc": ("body", *e.get("loc", ()))} for e in exc.errors(include_url=False)]
            for e in errors:
                e.pop("ctx", None)
            raise RequestValidationError(errors) from None
        # Decoding and validating arrays is CPU work: off the event loop, so probes stay fast under load.
        return options, await asyncio.to_thread(_decode_state, options.state)

    @router.post(
        "/v1/sample",
        summary="Sample complete worlds for a partial BEV state",
        description=(
            "JSON in (base64 .npy state) or `application/x-npy` in (options as query parameters). "
            "JSON out by default; `Accept: application/x-npy` returns the float16 samples array (n, 2, H, W) raw "
            "with the model version in `X-Model-Version`; `Accept: image/png` returns a picture of the input "
            "and the samples. Concurrent requests are merged into batched forward passes."
        ),
        response_model=SampleResponse,
        responses={
            200: {
                "content": {
                    NPY_MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"}},
                    PNG_MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"}},
                }
            },
            **problem_responses(401, 406, 413, 415, 422, 503),
        },
        openapi_extra={
            "requestBody": {
                "required": True,
                "content": {
                    "application/json": {"schema": {"$ref": "#/components/schemas/SampleRequest"}},
                    NPY_MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"}},
                },
            }
        },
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
    ) -> Response:
        started = time.perf_counter()
        wants = _wants(request)
        body, state = await _parse(request, n, temperature, seed)
        count = int(getattr(body, "n"))  # noqa: B009 - n is added by the factory-built model
        result: SampleResult = await services.sampling.sample(
            state, count, temperature=body.temperature, seed=body.seed, keep_observed=body.keep_observed
        )
        services.metrics.samples_served.inc(count)
        services.metrics.sample_requests.labels(format=wants.split("/")[-1]).inc()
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
        answer = SampleResponse(
            model_version=result.model_version,
            shape=list(samples16.shape),
            samples=await asyncio.to_thread(encode_b64_npy, samples16),
            seed=result.seed,
            elapsed_ms=elapsed_ms,
            batch_samples=result.batch_samples,
        )
        return JSONResponse(answer.model_dump(mode="json"), headers=headers)

    return router
