"""Per-client rate limit on ``POST /v1/sample`` (``api.rate_limit_per_key``) through a real uvicorn: a burst past
the rate is 429 with ``Retry-After``, another client is unaffected, the same client is admitted again after
waiting, and nothing is limited by default. Clients differ by source address (127.0.0.1 and 127.0.0.2, both
loopback) or, with a key set, by key. The bucket itself is checked with a clock the test advances."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import httpx
import pytest
from pydantic import ValidationError

from api.npy import encode_b64_npy
from api.rate_limit import TokenBucketLimiter
from tests.api.conftest import Checkpoint, LiveServer, make_settings, partial_road, register_model, wait_for

KEY = "rate-key"
RATE = 0.5  # one request, then one every 2 s: slow enough that a tiny model's answer never refills the bucket


def _start(live_server: Callable[..., LiveServer], data_dir: Path, model: Checkpoint, **api: object) -> LiveServer:
    settings = make_settings(data_dir, **api)
    register_model(settings, model, promote=True)
    server = live_server(settings)
    with server.client() as client:
        wait_for(lambda: client.get("/readyz").status_code == 200)
    return server


def _client_from(server: LiveServer, address: str, **headers: str) -> httpx.Client:
    return server.client(transport=httpx.HTTPTransport(local_address=address), headers=headers)


def _sample(client: httpx.Client) -> httpx.Response:
    return client.post("/v1/sample", json={"state": encode_b64_npy(partial_road()), "n": 1, "seed": 1})


def _assert_limited(answer: httpx.Response) -> int:
    assert answer.status_code == 429, answer.text
    assert answer.headers["content-type"].startswith("application/problem+json")
    problem = answer.json()
    assert problem["type"] == "urn:pwm:problem:rate-limited" and problem["status"] == 429
    assert problem["instance"] == "/v1/sample"
    retry_after = int(answer.headers["retry-after"])
    assert 1 <= retry_after <= 2
    return retry_after


def test_a_burst_past_the_rate_is_429_per_client_and_admitted_again_after_waiting(
    live_server: Callable[..., LiveServer], data_dir: Path, tiny_models: tuple[Checkpoint, Checkpoint]
) -> None:
    server = _start(live_server, data_dir, tiny_models[0], rate_limit_per_key=RATE)
    with _client_from(server, "127.0.0.1") as first, _client_from(server, "127.0.0.2") as second:
        assert _sample(first).status_code == 200
        retry_after = _assert_limited(_sample(first))
        _assert_limited(_sample(first))  # refused requests do not reset or drain the bucket further
        assert _sample(second).status_code == 200  # another client has its own bucket
        assert first.get("/healthz").status_code == 200  # only sampling is limited
        time.sleep(retry_after)
        assert _sample(first).status_code == 200
        _assert_limited(_sample(first))
        schema = first.get("/openapi.json").json()
    responses = schema["paths"]["/v1/sample"]["post"]["responses"]
    assert list(responses["429"]["content"]) == ["application/problem+json"]


def test_with_a_key_the_key_is_the_client_whatever_its_address(
    live_server: Callable[..., LiveServer], data_dir: Path, tiny_models: tuple[Checkpoint, Checkpoint]
) -> None:
    server = _start(live_server, data_dir, tiny_models[0], rate_limit_per_key=RATE, api_key=KEY)
    with (
        _client_from(server, "127.0.0.1", **{"X-API-Key": KEY}) as here,
        _client_from(server, "127.0.0.2", Authorization=f"Bearer {KEY}") as there,
        _client_from(server, "127.0.0.3") as keyless,
    ):
        assert _sample(here).status_code == 200
        _assert_limited(_sample(there))  # same key, other address: the same bucket
        assert _sample(keyless).status_code == 401  # the key check comes first


def test_off_by_default(
    live_server: Callable[..., LiveServer], data_dir: Path, tiny_models: tuple[Checkpoint, Checkpoint]
) -> None:
    assert make_settings(data_dir).api.rate_limit_per_key is None
    server = _start(live_server, data_dir, tiny_models[0])
    with server.client() as client:
        assert [_sample(client).status_code for _ in range(5)] == [200] * 5


@pytest.mark.parametrize("rate", [0, -1, float("inf"), float("nan")])
def test_a_rate_that_is_not_positive_and_finite_is_refused(data_dir: Path, rate: float) -> None:
    with pytest.raises(ValidationError, match="rate_limit_per_key"):
        make_settings(data_dir, rate_limit_per_key=rate)


class _Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_the_bucket_refills_at_the_rate_and_allows_a_burst() -> None:
    clock = _Clock()
    limiter = TokenBucketLimiter(4.0, clock=clock)
    assert [limiter.acquire("a") for _ in range(4)] == [0.0] * 4  # a burst of one second's worth
    assert limiter.acquire("a") == pytest.approx(0.25)
    clock.now += 0.125
    assert limiter.acquire("a") == pytest.approx(0.125)  # half a token back, none spent by the refusal
    clock.now += 0.125
    assert limiter.acquire("a") == 0.0
    assert limiter.acquire("b") == 0.0


def test_memory_is_bounded_idle_clients_are_dropped() -> None:
    clock = _Clock()
    limiter = TokenBucketLimiter(2.0, max_clients=3, clock=clock)
    for client in ("a", "b", "c", "d"):
        limiter.acquire(client)
    assert len(limiter) == 3  # the least recently seen ("a") made room
    assert limiter.acquire("b") == 0.0 and limiter.acquire("b") > 0  # "b" kept its state: one token left, then none
    clock.now += 1.0  # every bucket has refilled: each is as good as a fresh one
    limiter.acquire("e")
    assert len(limiter) == 1
    with pytest.raises(ValueError, match="rate_per_s"):
        TokenBucketLimiter(0.0)
