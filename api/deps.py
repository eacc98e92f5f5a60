"""Dependencies as annotated aliases, so route signatures stay short and typed: the app's services and the
optional API key of mutating calls."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated

from fastapi import Depends, Request
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from api.keys import key_matches, offered_key
from api.metrics import ApiMetrics
from api.problems import ApiProblem
from api.readiness import DatabaseMonitor
from service.jobs import JobQueue
from service.registry import ModelRegistry
from service.serving import SamplingService
from service.settings import Settings
from service.uploads import LogIntake

if TYPE_CHECKING:
    from replay.buffer import ReplayBuffer
    from service.runtime import Runtime


@dataclass
class Services:
    """What the routes call: the process's runtime (``service.runtime.open_runtime``, opened once in the app's
    lifespan) seen through typed properties, plus what only the API builds on it (upload intake, sampler,
    metrics). Nothing of the runtime is copied: the buffer a route sees is the runtime's."""

    runtime: Runtime
    intake: LogIntake | None
    sampling: SamplingService
    metrics: ApiMetrics
    database: DatabaseMonitor  # /readyz's database check, kept fresh beside the requests

    @property
    def settings(self) -> Settings:
        return self.runtime.settings

    @property
    def engine(self) -> Engine:
        return self.runtime.engine

    @property
    def factory(self) -> sessionmaker[Session]:
        return self.runtime.factory

    @property
    def registry(self) -> ModelRegistry:
        return self.runtime.registry

    @property
    def jobs(self) -> JobQueue:
        return self.runtime.queue

    @property
    def buffer(self) -> ReplayBuffer | None:
        """The replay buffer; None when it could not be opened (``replay`` answers 503 with the reason)."""
        return self.runtime.replay

    def replay(self) -> ReplayBuffer:
        """The replay buffer, or a 503 problem naming why there is none."""
        if self.runtime.replay is None:
            raise self._unavailable()
        return self.runtime.replay

    def uploads(self) -> LogIntake:
        if self.intake is None:
            raise self._unavailable()
        return self.intake

    def _unavailable(self) -> ApiProblem:
        reason = self.runtime.replay_error or "no buffer"
        return ApiProblem(503, "buffer-unavailable", "Replay buffer unavailable", reason)


async def get_services(request: Request) -> Services:
    # async, as require_api_key: FastAPI runs a plain ``def`` dependency in its thread pool, a thread hop (and a
    # wait for the interpreter lock) on every request, which a sampling burst makes slow for /readyz too.
    services: Services | None = getattr(request.app.state, "services", None)
    if services is None:
        raise ApiProblem(503, "starting", "Service starting", "the server is still starting; retry shortly")
    return services


ServicesDep = Annotated[Services, Depends(get_services)]

_bearer = HTTPBearer(auto_error=False, description="the API key as a bearer token (when PWM_API_KEY is set)")
_key_header = APIKeyHeader(name="X-API-Key", auto_error=False, description="the API key (when PWM_API_KEY is set)")


async def require_api_key(
    services: ServicesDep,
    request: Request,
    _bearer_scheme: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    _header_scheme: Annotated[str | None, Depends(_key_header)],
) -> None:
    """Mutating calls need the key when one is configured; compared in constant time. The key is read by
    ``api.keys.offered_key``, as the read guard and the rate limit read it; the two security schemes are
    declared here so that the OpenAPI document names both ways of sending it."""
    expected = services.settings.api.api_key
    if not expected:
        return
    if not key_matches(offered_key(request), expected):
        raise ApiProblem(
            401,
            "unauthorized",
            "Unauthorized",
            "this call needs the API key: 'Authorization: Bearer <key>' or 'X-API-Key: <key>'",
            headers={"WWW-Authenticate": 'Bearer realm="pwm"'},
        )


ApiKeyDep = Depends(require_api_key)
