"""The API key a request carries, read one way for every check: the key guard on reads (``api.middleware``), the
key dependency of mutating routes (``api.deps.require_api_key``) and the per-key rate limit (``api.rate_limit``)."""

from __future__ import annotations

import secrets

from starlette.requests import Request


def offered_key(request: Request) -> str | None:
    """The key a request carries: ``Authorization: Bearer <key>`` or ``X-API-Key: <key>``."""
    authorization = request.headers.get("authorization", "")
    scheme, _, credentials = authorization.partition(" ")
    if scheme.lower() == "bearer" and credentials.strip():
        return credentials.strip()
    return request.headers.get("x-api-key")


def key_matches(offered: str | None, expected: str) -> bool:
    """Whether ``offered`` is the configured key, compared in constant time."""
    return offered is not None and secrets.compare_digest(offered.encode("utf-8"), expected.encode("utf-8"))
