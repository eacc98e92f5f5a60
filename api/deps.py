"""Dependencies as annotated aliases, so route signatures stay short and typed: the app's services and the
optional API key of mutating calls."""

from __future__ import annotations

import secrets
from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated

from fastapi import Depends, Request
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from api.metrics import ApiMetrics
from api.problems import ApiProblem
from service.jobs import JobQueue
from service.registry import ModelRegistry
from service.serving import SamplingService
from service.settings import Settings
from service.uploads import LogIntake

if TYPE_CHECKING:
    from replay.buffer import ReplayBuffer


@dataclass
class Services:
    """Everything the routes call, built once per app in its lifespan from the process's runtime
    (``service.runtime.open_runtime``)."""

    settings: Settings
    engine: Engine
    factory: sessionmaker[Session]
    registry: ModelRegistry
    jobs: JobQueue
    buffer: ReplayBuffer | None  # None when it could not be opened (reason below)
    intake: LogIntake | None
    sampling: SamplingService
    metrics: ApiMetrics
    buffer_error: str | None = None

    def replay(self) -> ReplayBuffer:
        """The replay buffer, or a 503 problem naming why there is none."""
        if self.buffer is None:
            raise ApiProblem(503, "buffer-unavailable", "Replay buffer unavailable", self.buffer_error or "no buffer")
        return self.buffer

    def uploads(self) -> LogIntake:
        if self.intake is None:
            raise ApiProblem(503, "buffer-unavailable", "Replay buffer unavailable", self.buffer_error or "no buffer")
        return self.intake


def get_services(request: Request) -> Services:
    services: Services | None = getattr(request.app.state, "services", None)
    if services is None:
        raise ApiProblem(503, "starting", "Service starting", "the server is still starting; retry shortly")
    return services


ServicesDep = Annotated[Services, Depends(get_services)]

_bearer = HTTPBearer(auto_error=False, description="the API key as a bearer token (when PWM_API_KEY is set)")
_key_header = APIKeyHeader(name="X-API-Key", auto_error=False, description="the API key (when PWM_API_KEY is set)")


def require_api_key(
    services: ServicesDep,
    bearer: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    header_key: Annotated[str | None, Depends(_key_header)],
) -> None:
    """Mutating calls need the key when one is configured; compared in constant time."""
    expected = services.settings.api.api_key
    if not expected:
        return
    offered = bearer.credentials if bearer is not None else header_key
    if offered is None or not secrets.compare_digest(offered.encode("utf-8"), expected.encode("utf-8")):
        raise ApiProblem(
            401,
            "unauthorized",
            "Unauthorized",
            "this call needs the API key: 'Authorization: Bearer <key>' or 'X-API-Key: <key>'",
            headers={"WWW-Authenticate": 'Bearer realm="pwm"'},
        )


ApiKeyDep = Depends(require_api_key)
