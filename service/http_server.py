"""The one place a uvicorn server is configured from settings, for ``pwm serve`` and ``pwm run`` alike.

Connection-level limits come from ``api`` settings: ``max_connections`` (uvicorn's ``limit_concurrency``: with that
many connections or requests open, a new request gets a plain-text 503 at once), ``keep_alive_s`` (an idle
keep-alive connection is closed) and ``max_header_bytes`` (h11's bound on what is buffered of an incomplete request
head: past it 400 and the connection closed). uvicorn itself has no header read timeout, so :class:`HeaderTimeoutH11`
adds one (``header_timeout_s``): a connection whose next request head is not whole that long after it opened, or after
its last response, is closed. uvicorn keeps accepting connections past ``max_connections`` (it refuses requests, not
sockets).
"""

from __future__ import annotations

import asyncio
import ipaddress
from typing import Any

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.errors import ServiceError
from service.settings import Settings


class OpenBindError(ServiceError, ValueError):
    """A bind to a non-loopback address with no API key and no explicit ``allow_open``: refused before serving."""


def is_loopback(host: str) -> bool:
    """Whether ``host`` is reachable from this machine only. A name other than ``localhost`` counts as open: what
    it resolves to can change, and guessing wrong would expose the API."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_bind(settings: Settings, host: str | None = None) -> None:
    """Refuse to serve on a non-loopback ``host`` (default ``api.host``) without ``api.api_key`` unless
    ``api.allow_open`` says so: an open API lets anyone on the network upload logs and drive training."""
    api = settings.api
    bound = host if host is not None else api.host
    if is_loopback(bound) or api.api_key or api.allow_open:
        return
    raise OpenBindError(
        f"refusing to serve on {bound} without an API key: set PWM_API_KEY (or --api-key), "
        "or pass --allow-open (setting api.allow_open) to serve it open on purpose"
    )


class HeaderTimeoutH11(H11Protocol):
    """uvicorn's h11 protocol with a deadline for each request head (``header_timeout_s``).

    The deadline starts when the connection opens and again when a response completes (the next request's head,
    idle time included), and ends when h11 has the whole head (the client's state leaves IDLE). uvicorn's own
    keep-alive timer cannot serve: any byte received cancels it, so a head sent a byte at a time would never time
    out."""

    header_timeout_s: float = 10.0
    _head_deadline: asyncio.TimerHandle | None = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_head_deadline()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        self._disarm_if_head_complete()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing():
            self._arm_head_deadline()
            self._disarm_if_head_complete()  # a pipelined request may already be whole

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_head_deadline()
        super().connection_lost(exc)

    def _arm_head_deadline(self) -> None:
        self._cancel_head_deadline()
        self._head_deadline = self.loop.call_later(self.header_timeout_s, self._head_too_slow)

    def _cancel_head_deadline(self) -> None:
        if self._head_deadline is not None:
            self._head_deadline.cancel()
            self._head_deadline = None

    def _disarm_if_head_complete(self) -> None:
        if self.conn.their_state is not h11.IDLE:
            self._cancel_head_deadline()

    def _head_too_slow(self) -> None:
        self._head_deadline = None
        if not self.transport.is_closing():
            try:
                self.conn.send(h11.ConnectionClosed())
            except h11.LocalProtocolError:  # h11 already failed the connection: just close it
                pass
            self.transport.close()


def header_timeout_protocol(seconds: float) -> type[HeaderTimeoutH11]:
    """The protocol class uvicorn instantiates per connection, with ``seconds`` as its header deadline."""
    return type("HeaderTimeoutH11", (HeaderTimeoutH11,), {"header_timeout_s": seconds})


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
        # h11 (not "auto", which would pick httptools when installed): max_header_bytes is an h11 option, and the
        # header deadline is built on uvicorn's h11 protocol.
        http=header_timeout_protocol(api.header_timeout_s),
        limit_concurrency=api.max_connections,
        timeout_keep_alive=api.keep_alive_s,
        h11_max_incomplete_event_size=api.max_header_bytes,
        log_level=(log_level or settings.log_level).lower(),
        access_log=access_log,
        # uvicorn's own loggers go through pwm's logging setup instead of uvicorn's default dictConfig.
        log_config=None,
    )
