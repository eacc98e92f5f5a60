"""RFC 9457 problem details: the one place where typed errors of every package become HTTP responses.

Every error answer is ``application/problem+json`` with ``type``, ``title``, ``status``, ``detail`` and
``instance`` (the request path). Bad input is always a 4xx; a 500 means a bug and never echoes internals.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from durable import is_disk_full
from perception.errors import DecompressionBombError, PerceptionError
from replay.errors import (
    BlobError,
    CapacityError,
    DatabaseUnavailableError,
    EmptyBufferError,
    InvalidSampleError,
    ReplayError,
    UnknownStrategyError,
)
from service.errors import (
    ConflictError,
    DeadlineExceededError,
    NoModelError,
    NotFoundError,
    OverloadedError,
    ServiceError,
    UploadDiskFullError,
    UploadError,
    UploadStorageError,
    UploadTooLargeError,
)
from sim.errors import SimError
from worldmodel.errors import (
    CheckpointError,
    InvalidRequestError,
    InvalidStateError,
    UnknownPresetError,
    WorldModelError,
)

log = logging.getLogger(__name__)

PROBLEM_JSON = "application/problem+json"
TYPE_PREFIX = "urn:pwm:problem:"


class Problem(BaseModel):
    """An RFC 9457 problem details object."""

    model_config = ConfigDict(extra="allow")

    type: str = Field(description="URI naming the problem kind", examples=["urn:pwm:problem:invalid-state"])
    title: str = Field(description="short summary of the problem kind", examples=["Invalid state"])
    status: int = Field(description="HTTP status code", ge=400, le=599, examples=[422])
    detail: str = Field(description="what was wrong with this request", examples=["road must lie in [0, 1]"])
    instance: str = Field(description="the request path", examples=["/v1/sample"])


class ApiProblem(Exception):
    """An HTTP-level refusal raised by the api layer itself (media types, auth, body size)."""

    def __init__(
        self, status: int, slug: str, title: str, detail: str, headers: dict[str, str] | None = None, **extra: Any
    ) -> None:
        super().__init__(detail)
        self.status, self.slug, self.title, self.detail = status, slug, title, detail
        self.headers = headers or {}
        self.extra = extra


# A write that found the server's disk full: the same answer from a typed error and from a bare OSError.
_DISK_FULL = (507, "insufficient-storage", "Insufficient storage")

# Most specific first: the first matching class decides the status.
ERROR_MAP: list[tuple[type[BaseException], int, str, str]] = [
    (UploadTooLargeError, 413, "upload-too-large", "Upload too large"),
    (DecompressionBombError, 422, "decompression-bomb", "Decompression bomb refused"),
    (UploadError, 422, "invalid-upload", "Invalid upload"),
    (NotFoundError, 404, "not-found", "Not found"),
    (ConflictError, 409, "conflict", "Conflict"),
    (UploadDiskFullError, *_DISK_FULL),
    (UploadStorageError, 503, "storage-unavailable", "Object store unavailable"),
    (NoModelError, 503, "no-model", "No model loaded"),
    (OverloadedError, 503, "overloaded", "Sampling queue full"),
    (DeadlineExceededError, 504, "deadline-exceeded", "Deadline exceeded"),
    (ServiceError, 400, "service-error", "Request refused"),
    (InvalidStateError, 422, "invalid-state", "Invalid state"),
    (InvalidRequestError, 422, "invalid-request", "Invalid sampling request"),
    (UnknownPresetError, 422, "unknown-preset", "Unknown preset"),
    (CheckpointError, 503, "checkpoint-unavailable", "Checkpoint unavailable"),
    (WorldModelError, 400, "world-model-error", "World model refused the request"),
    (DatabaseUnavailableError, 503, "database-unavailable", "Database unavailable"),
    (EmptyBufferError, 409, "empty-buffer", "Replay buffer is empty"),
    (InvalidSampleError, 422, "invalid-sample", "Invalid sample"),
    (UnknownStrategyError, 422, "unknown-strategy", "Unknown sampling strategy"),
    (CapacityError, 422, "capacity", "Capacity setting refused"),
    (BlobError, 503, "blob-store", "Blob store unavailable"),
    (ReplayError, 400, "replay-error", "Replay buffer refused the request"),
    (PerceptionError, 422, "invalid-log", "Invalid drive log"),
    (SimError, 422, "simulation-error", "Simulation refused"),
]

_STATUS_TITLES = {
    400: "Bad request",
    401: "Unauthorized",
    403: "Forbidden",
    404: "Not found",
    405: "Method not allowed",
    406: "Not acceptable",
    409: "Conflict",
    411: "Length required",
    413: "Content too large",
    415: "Unsupported media type",
    422: "Unprocessable content",
    429: "Too many requests",
    500: "Internal server error",
    499: "Client closed request",
    503: "Service unavailable",
    504: "Gateway timeout",
    507: "Insufficient storage",
}

# Answers the client may repeat later as they are: each gets a Retry-After, in seconds unless the error says.
_RETRY_LATER = (503, 507)
_RETRY_AFTER_S = 5

DisconnectObserver = Callable[[str], None]  # called with the route template of a request whose client went away


def problem_response(
    request: Request,
    status: int,
    slug: str,
    title: str,
    detail: str,
    headers: dict[str, str] | None = None,
    **extra: Any,
) -> JSONResponse:
    body = {
        "type": TYPE_PREFIX + slug,
        "title": title,
        "status": status,
        "detail": detail,
        "instance": request.url.path,
        **extra,
    }
    return JSONResponse(body, status_code=status, media_type=PROBLEM_JSON, headers=headers)


def _classify(exc: BaseException) -> tuple[int, str, str]:
    for cls, status, slug, title in ERROR_MAP:
        if isinstance(exc, cls):
            return status, slug, title
    return 500, "internal", "Internal server error"


async def _typed_error(request: Request, exc: Exception) -> JSONResponse:
    status, slug, title = _classify(exc)
    if status >= 500 and status not in (503, 504, 507):
        log.exception("unhandled error on %s", request.url.path, exc_info=exc)
        return problem_response(request, 500, slug, title, "the server failed; the error was logged")
    detail = str(exc).strip().splitlines()[0] if str(exc).strip() else title
    headers = {"Retry-After": str(getattr(exc, "retry_after_s", _RETRY_AFTER_S))} if status in _RETRY_LATER else None
    return problem_response(request, status, slug, title, detail, headers=headers)


async def _api_problem(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ApiProblem)
    return problem_response(request, exc.status, exc.slug, exc.title, exc.detail, exc.headers, **exc.extra)


async def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    errors = [
        {"loc": [str(p) for p in err.get("loc", ())], "msg": str(err.get("msg", "")), "type": str(err.get("type", ""))}
        for err in exc.errors()
    ]
    first = errors[0] if errors else {"loc": [], "msg": "invalid request"}
    where = ".".join(first["loc"])
    detail = f"{where}: {first['msg']}" if where else str(first["msg"])
    return problem_response(request, 422, "validation", "Request validation failed", detail, errors=errors)


async def _http_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    status = exc.status_code
    title = _STATUS_TITLES.get(status, "Error")
    detail = exc.detail if isinstance(exc.detail, str) else title
    slug = title.lower().replace(" ", "-")
    return problem_response(request, status, slug, title, detail, headers=dict(exc.headers or {}))


async def _unhandled(request: Request, exc: Exception) -> JSONResponse:
    if is_disk_full(exc):
        # No bug and nothing the client did wrong: a write found the server's disk full; it may work later.
        log.warning("disk full on %s: %s", request.url.path, exc)
        detail = "no space left on the server's disk; try again once space is freed"
        return problem_response(request, *_DISK_FULL, detail, headers={"Retry-After": str(_RETRY_AFTER_S)})
    log.exception("unhandled error on %s", request.url.path, exc_info=exc)
    return problem_response(request, 500, "internal", "Internal server error", "the server failed; it was logged")


def _disconnect_handler(on_disconnect: DisconnectObserver | None) -> Callable[..., Any]:
    async def client_gone(request: Request, exc: Exception) -> JSONResponse:
        # Not a server failure: one info line, no traceback. The answer goes nowhere; 499 (nginx's code) is
        # what the request timer records.
        route = getattr(request.scope.get("route"), "path", None) or "unmatched"
        log.info("client went away during %s %s", request.method, request.url.path)
        if on_disconnect is not None:
            on_disconnect(route)
        return problem_response(request, 499, "client-closed", "Client closed request", "the client disconnected")

    return client_gone


def install_problem_handlers(app: FastAPI, on_disconnect: DisconnectObserver | None = None) -> None:
    """Register the handlers; every package's base error is mapped, anything else is a logged 500. A client
    that disconnects is logged at info and reported to ``on_disconnect``."""
    app.add_exception_handler(ClientDisconnect, _disconnect_handler(on_disconnect))
    app.add_exception_handler(ApiProblem, _api_problem)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    for base in (ServiceError, WorldModelError, ReplayError, PerceptionError, SimError):
        app.add_exception_handler(base, _typed_error)
    app.add_exception_handler(Exception, _unhandled)


def problem_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries documenting problem answers for ``statuses``."""
    return {
        status: {
            "description": _STATUS_TITLES.get(status, "Error"),
            "content": {PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/Problem"}}},
        }
        for status in statuses
    }
