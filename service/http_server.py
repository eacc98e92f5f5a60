"""The one place a uvicorn server is configured from settings, for ``pwm serve`` and ``pwm run`` alike.

Connection-level limits come from ``api`` settings: ``max_connections`` (uvicorn's ``limit_concurrency``: with that
many connections or requests open, a new request gets a plain-text 503 at once), ``keep_alive_s`` (an idle
keep-alive connection is closed) and ``max_header_bytes`` (h11's bound on what is buffered of an incomplete request
head: past it 400 and the connection closed). uvicorn has no header read timeout: a connection that never finishes
its headers stays open, and counts against ``max_connections``, until the client goes; uvicorn keeps accepting
connections past the limit (it refuses requests, not sockets).
"""

from __future__ import annotations

from typing import Any

import uvicorn

from service.settings import Settings


def server_config(
    app: Any,
    settings: Settings,
    *,
    host: str | None = None,
    port: int | None = None,
    log_level: str | None = None,
    access_log: bool = False,
) -> uvicorn.Config:
    """A uvicorn config for ``app`` with the settings' address and connection limits; ``host``, ``port`` and
    ``log_level`` override the settings' values (``log_level`` defaults to ``settings.log_level``)."""
    api = settings.api
    return uvicorn.Config(
        app,
        host=host if host is not None else api.host,
        port=port if port is not None else api.port,
        # h11 named rather than "auto": with httptools installed, "auto" would pick it and max_header_bytes,
        # an h11 option, would silently stop applying.
        http="h11",
        limit_concurrency=api.max_connections,
        timeout_keep_alive=api.keep_alive_s,
        h11_max_incomplete_event_size=api.max_header_bytes,
        log_level=(log_level or settings.log_level).lower(),
        access_log=access_log,
        # uvicorn's own loggers go through pwm's logging setup instead of uvicorn's default dictConfig.
        log_config=None,
    )
