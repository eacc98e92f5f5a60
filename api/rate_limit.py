"""Per-client rate limit for sampling: a token bucket per client (``api.rate_limit_per_key``), refused with 429.

The admission queue bounds the work of everyone together (503 when full); this bounds one client's share, so a
single client cannot keep the queue full for the rest. A client is its API key when the server has one (the key
was verified before this runs) and its address otherwise: without a configured key a presented one proves
nothing, and trusting it would let a client pick a fresh bucket per request.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

from starlette.requests import Request

from api.keys import offered_key
from api.problems import ApiProblem
from service.settings import ApiSettings

MAX_CLIENTS = 10_000  # buckets kept at most; past it the least recently seen client starts afresh


@dataclass
class _Bucket:
    tokens: float
    updated: float


class TokenBucketLimiter:
    """``rate_per_s`` requests a second per client, in bursts of up to ``burst``. Memory is bounded: a bucket idle
    long enough to have refilled is dropped (a fresh one is the same), and at most ``max_clients`` are kept.
    Not thread-safe: it is called from the event loop only."""

    def __init__(
        self,
        rate_per_s: float,
        burst: float | None = None,
        max_clients: int = MAX_CLIENTS,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not (math.isfinite(rate_per_s) and rate_per_s > 0):
            raise ValueError(f"rate_per_s must be positive, not {rate_per_s}")
        self.rate_per_s = rate_per_s
        self.burst = max(1.0, rate_per_s) if burst is None else burst
        if self.burst < 1:
            raise ValueError(f"burst must be at least one request, not {self.burst}")
        self.max_clients = max_clients
        self._clock = clock
        self._idle_s = self.burst / rate_per_s  # time for an empty bucket to refill completely
        self._buckets: OrderedDict[str, _Bucket] = OrderedDict()  # least recently seen first

    def __len__(self) -> int:
        return len(self._buckets)

    def acquire(self, client: str) -> float:
        """Takes one token for ``client``: 0.0 when admitted, else the seconds until a token is there."""
        now = self._clock()
        self._evict_idle(now)
        bucket = self._buckets.get(client)
        if bucket is None:
            if len(self._buckets) >= self.max_clients:
                self._buckets.popitem(last=False)
            bucket = self._buckets[client] = _Bucket(self.burst, now)
        else:
            bucket.tokens = min(self.burst, bucket.tokens + (now - bucket.updated) * self.rate_per_s)
            bucket.updated = now
            self._buckets.move_to_end(client)
        if bucket.tokens >= 1.0:
            bucket.tokens -= 1.0
            return 0.0
        return (1.0 - bucket.tokens) / self.rate_per_s

    def _evict_idle(self, now: float) -> None:
        # Ordered by last use: the first bucket that is not yet full again ends the sweep.
        while self._buckets:
            oldest = next(iter(self._buckets.values()))
            if now - oldest.updated < self._idle_s:
                return
            self._buckets.popitem(last=False)


def get_rate_limiter(settings: ApiSettings) -> TokenBucketLimiter | None:
    """The limiter for ``api.rate_limit_per_key``; None when it is off."""
    if settings.rate_limit_per_key is None:
        return None
    return TokenBucketLimiter(settings.rate_limit_per_key)


def client_identity(request: Request, keyed: bool) -> str:
    """The bucket a request counts against: its (verified) key when ``keyed``, else its address."""
    if keyed:
        offered = offered_key(request)
        if offered:
            # A digest, so the limiter never holds the secret itself.
            return "key:" + hashlib.sha256(offered.encode("utf-8")).hexdigest()[:32]
    return "addr:" + (request.client.host if request.client is not None else "unknown")


def enforce(limiter: TokenBucketLimiter | None, request: Request, keyed: bool) -> None:
    """429 problem with ``Retry-After`` (whole seconds, at least 1) when the client is past its rate."""
    if limiter is None:
        return
    wait_s = limiter.acquire(client_identity(request, keyed))
    if wait_s > 0:
        raise ApiProblem(
            429,
            "rate-limited",
            "Too many requests",
            f"past this client's {limiter.rate_per_s:g} sampling requests per second; retry in {wait_s:.2f} s",
            headers={"Retry-After": str(max(1, math.ceil(wait_s)))},
        )
