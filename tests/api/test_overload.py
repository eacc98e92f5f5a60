"""Overload and hostile clients through a real uvicorn: bounded queue (503), deadlines (504), abandoned requests
dropped before the model, bodies refused before they are read (413), deep JSON, strict types, HEAD, and the key
on reads when ``protect_reads`` is set."""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from api.npy import encode_b64_npy
from service.serving import AdmissionCounters
from tests.api.conftest import (
    Checkpoint,
    LiveServer,
    make_settings,
    partial_road,
    register_model,
    status_line,
    wait_for,
)

KEY = "s3cret-key"
BODY_LIMIT = 2**20


def _start(root: Path, model: Checkpoint, **api: object) -> LiveServer:
    data_dir = root / "var"
    data_dir.mkdir()
    settings = make_settings(data_dir, **api)
    register_model(settings, model)
    server = LiveServer(settings).__enter__()
    with server.client() as client:
        wait_for(lambda: client.get("/readyz").status_code == 200)
    return server


@pytest.fixture(scope="module")
def slow_batcher(
    tmp_path_factory: pytest.TempPathFactory, tiny_models: tuple[Checkpoint, Checkpoint]
) -> Iterator[LiveServer]:
    """A server whose batcher waits 1.5 s for more work: requests sit in its queue long enough to observe."""
    server = _start(
        tmp_path_factory.mktemp("slow"),
        tiny_models[0],
        max_batch_wait_ms=1500,
        max_queued_samples=16,
        max_sample_body_bytes=BODY_LIMIT,
    )
    yield server
    server.__exit__(None, None, None)


def _counters(server: LiveServer) -> AdmissionCounters:
    counters: AdmissionCounters = server.app.state.services.sampling.counters()
    return counters


def _body(n: int) -> dict[str, object]:
    return {"state": encode_b64_npy(partial_road()), "n": n, "seed": 1}


def _problem(answer: httpx.Response, status: int, slug: str) -> dict[str, object]:
    assert answer.status_code == status, answer.text
    assert answer.headers["content-type"].startswith("application/problem+json")
    body: dict[str, object] = answer.json()
    assert body["status"] == status and body["type"] == f"urn:pwm:problem:{slug}"
    return body


def _raw_request(server: LiveServer, head: str, body: bytes = b"") -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", server.port), timeout=30)
    sock.sendall(head.encode("latin-1") + b"\r\n" + body)
    return sock


def test_a_full_queue_answers_503_with_retry_after_and_recovers(slow_batcher: LiveServer) -> None:
    before = _counters(slow_batcher)
    first: list[httpx.Response] = []
    with slow_batcher.client() as client:
        worker = threading.Thread(target=lambda: first.append(client.post("/v1/sample", json=_body(16))))
        worker.start()
        wait_for(lambda: _counters(slow_batcher).queued_samples == 16, timeout=10)
        with slow_batcher.client() as other:
            refused = other.post("/v1/sample", json=_body(1))
        problem = _problem(refused, 503, "overloaded")
        assert "16 of 16 samples" in str(problem["detail"])
        assert refused.headers["retry-after"].isdigit() and int(refused.headers["retry-after"]) >= 1
        worker.join(30)
        assert first[0].status_code == 200 and first[0].json()["shape"][0] == 16
        assert client.post("/v1/sample", json=_body(1)).status_code == 200  # room again
        metrics = client.get("/metrics").text
    after = _counters(slow_batcher)
    assert after.shed - before.shed == 1 and after.computed_requests - before.computed_requests == 2
    assert f"pwm_sample_shed_total {float(after.shed)}" in metrics
    assert "pwm_sample_queue_samples 0.0" in metrics


def test_past_the_deadline_is_504_and_the_work_never_reaches_the_model(slow_batcher: LiveServer) -> None:
    before = _counters(slow_batcher)
    with slow_batcher.client() as client:
        late = client.post("/v1/sample", json=_body(2), headers={"X-Deadline-S": "0.2"})
        _problem(late, 504, "deadline-exceeded")
        also_late = client.post("/v1/sample", params={"deadline_s": 0.2}, json=_body(2))
        _problem(also_late, 504, "deadline-exceeded")
        _problem(client.post("/v1/sample", json=_body(2), headers={"X-Deadline-S": "soon"}), 422, "invalid-deadline")
        _problem(client.post("/v1/sample", json=_body(2), headers={"X-Deadline-S": "-1"}), 422, "invalid-deadline")
        time.sleep(1.6)  # past the batcher's wait: had the work stayed queued, a pass would have run it
        after = _counters(slow_batcher)
        assert after.expired - before.expired == 2
        assert after.computed_requests == before.computed_requests and after.queued_samples == 0
        assert "pwm_sample_expired_total" in client.get("/metrics").text


def test_an_abandoned_request_is_dropped_before_the_model_and_logged_at_info(
    slow_batcher: LiveServer, caplog: pytest.LogCaptureFixture
) -> None:
    import json

    before = _counters(slow_batcher)
    body = json.dumps(_body(4)).encode()
    head = (
        f"POST /v1/sample HTTP/1.1\r\nHost: test\r\nContent-Type: application/json\r\nContent-Length: {len(body)}\r\n"
    )
    with caplog.at_level(logging.INFO):
        sock = _raw_request(slow_batcher, head, body)
        wait_for(lambda: _counters(slow_batcher).queued_requests == 1, timeout=10)
        sock.close()  # the client gives up while its request waits for a pass
        wait_for(lambda: _counters(slow_batcher).abandoned - before.abandoned == 1, timeout=10)
        assert _counters(slow_batcher).queued_samples == 0
        time.sleep(1.6)  # the batcher's wait runs out with nothing left to pass to the model
    after = _counters(slow_batcher)
    assert after.computed_requests == before.computed_requests and after.passes == before.passes
    gone = [r for r in caplog.records if "client went away" in r.getMessage()]
    assert [(r.levelno, r.exc_info) for r in gone] == [(logging.INFO, None)]
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]
    with slow_batcher.client() as client:
        metrics = client.get("/metrics").text
        assert 'pwm_client_disconnects_total{route="/v1/sample"} 1.0' in metrics
        assert client.post("/v1/sample", json=_body(1)).status_code == 200


def test_bodies_above_the_limit_are_refused_before_they_are_read(slow_batcher: LiveServer) -> None:
    # Declared too large: answered at once, with only a sliver of the 300 MB ever sent.
    declared = _raw_request(
        slow_batcher,
        "POST /v1/sample HTTP/1.1\r\nHost: test\r\nContent-Type: application/x-npy\r\nContent-Length: 300000000\r\n",
        b"\x93NUMPY" + b"\0" * 65536,
    )
    with declared:
        assert status_line(declared) == "HTTP/1.1 413 Request Entity Too Large"
    # Streamed without a length: cut at the limit while the body is still coming (the last chunk never sent).
    chunked = _raw_request(
        slow_batcher,
        "POST /v1/sample HTTP/1.1\r\nHost: test\r\nContent-Type: application/json\r\nTransfer-Encoding: chunked\r\n",
    )
    with chunked:
        piece = b"[" + b" " * 65535
        for _ in range(2 * BODY_LIMIT // len(piece)):
            chunked.sendall(f"{len(piece):x}\r\n".encode() + piece + b"\r\n")
        assert status_line(chunked) == "HTTP/1.1 413 Request Entity Too Large"
    with slow_batcher.client() as client:
        _problem(client.post("/v1/sample", content=b"[" * (BODY_LIMIT + 1)), 413, "body-too-large")
        assert client.get("/healthz").status_code == 200


@pytest.mark.parametrize("depth", [5_000, 100_000])
def test_deeply_nested_json_is_a_422_not_a_500(slow_batcher: LiveServer, depth: int) -> None:
    with slow_batcher.client() as client:
        nested = _problem(client.post("/v1/sample", content=b"[" * depth + b"]" * depth), 422, "json-too-deep")
        assert "32 levels" in str(nested["detail"])
        objects = b'{"a":' * depth + b"1" + b"}" * depth
        _problem(client.post("/v1/sample", content=objects), 422, "json-too-deep")
        brackets_in_a_string = {"state": "[" * 100, "n": 1}  # not nesting: reaches the state decoder
        _problem(client.post("/v1/sample", json=brackets_in_a_string), 422, "invalid-npy")
        assert client.get("/healthz").status_code == 200


@pytest.mark.parametrize(
    "change",
    [{"n": "3"}, {"n": True}, {"n": 3.0}, {"keep_observed": "yes"}, {"keep_observed": 1}, {"seed": "7"}],
    ids=["n-string", "n-bool", "n-float", "keep-observed-string", "keep-observed-int", "seed-string"],
)
def test_no_coercion_of_request_fields(slow_batcher: LiveServer, change: dict[str, object]) -> None:
    with slow_batcher.client() as client:
        problem = _problem(client.post("/v1/sample", json={**_body(2), **change}), 422, "validation")
        assert str(problem["detail"]).startswith(f"body.{next(iter(change))}")


def test_head_answers_wherever_get_does_and_422_is_documented_as_a_problem(slow_batcher: LiveServer) -> None:
    with slow_batcher.client() as client:
        for path in ("/healthz", "/readyz", "/metrics", "/v1/logs", "/v1/models", "/v1/models/current"):
            head = client.head(path)
            get = client.get(path)
            assert head.status_code == get.status_code == 200, path
            assert head.content == b"" and head.headers["content-type"] == get.headers["content-type"]
        assert client.head("/v1/logs/999999").status_code == 404
        schema = client.get("/openapi.json").json()
    invalid = schema["paths"]["/v1/sample"]["post"]["responses"]["422"]
    assert list(invalid["content"]) == ["application/problem+json"]
    assert "HTTPValidationError" not in str(schema)
    assert schema["paths"]["/v1/logs"]["get"]["responses"]["422"]["content"] == invalid["content"]


def test_protect_reads_needs_the_key_everywhere_but_the_probes(
    tmp_path_factory: pytest.TempPathFactory, tiny_models: tuple[Checkpoint, Checkpoint]
) -> None:
    server = _start(tmp_path_factory.mktemp("guarded"), tiny_models[0], api_key=KEY, protect_reads=True)
    try:
        with server.client() as client:
            for path in ("/v1/logs", "/v1/logs/1", "/v1/models", "/v1/models/current", "/v1/replay/stats"):
                _problem(client.get(path), 401, "unauthorized")
            for path in ("/v1/training", "/metrics", "/openapi.json", "/docs"):
                _problem(client.get(path), 401, "unauthorized")
            assert client.head("/v1/logs").status_code == 401
            _problem(client.post("/v1/sample", json=_body(1)), 401, "unauthorized")
            _problem(client.get("/v1/logs", headers={"X-API-Key": "wrong"}), 401, "unauthorized")
            assert client.get("/healthz").status_code == 200 and client.get("/readyz").status_code == 200
            assert client.get("/v1/logs", headers={"X-API-Key": KEY}).json()["total"] == 0
            assert client.get("/metrics", headers={"Authorization": f"Bearer {KEY}"}).status_code == 200
    finally:
        server.__exit__(None, None, None)
