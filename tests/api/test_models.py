"""The registry through the API: hot swap under a stream of requests, a broken version kept out, rollback,
the API key, training state and trigger, metrics."""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import httpx
import pytest

from api.npy import encode_b64_npy
from tests.api.conftest import Checkpoint, LiveServer, make_settings, partial_road, register_model, wait_for

KEY = "s3cret-key"


def _served(client: httpx.Client) -> str | None:
    version: str | None = client.get("/v1/models/current").json()["served"]["version"]
    return version


def test_hot_swap_under_a_request_stream_has_zero_failures(
    live_server: Callable[..., LiveServer], data_dir: Path, tiny_models: tuple[Checkpoint, Checkpoint]
) -> None:
    first, second = tiny_models
    settings = make_settings(data_dir)
    register_model(settings, first)
    register_model(settings, second)  # a candidate until promoted
    broken = Checkpoint(data_dir / "no-such-checkpoint", "tiny-broken")
    register_model(settings, broken)
    server = live_server(settings)
    body = {"state": encode_b64_npy(partial_road()), "n": 2}
    seen: Counter[str] = Counter()
    failures: list[str] = []
    stop = threading.Event()

    def stream() -> None:
        with server.client() as client:
            while not stop.is_set():
                answer = client.post("/v1/sample", json=body)
                if answer.status_code != 200:
                    failures.append(f"{answer.status_code} {answer.text[:200]}")
                else:
                    seen[answer.json()["model_version"]] += 1

    workers = [threading.Thread(target=stream) for _ in range(3)]
    for worker in workers:
        worker.start()
    try:
        with server.client() as client:
            wait_for(lambda: seen[first.version] >= 5)
            assert client.post(f"/v1/models/{second.version}/promote").json()["status"] == "promoted"
            wait_for(lambda: seen[second.version] >= 5)
            # A version that cannot load is promoted: the server keeps answering with the one it has.
            client.post(f"/v1/models/{broken.version}/promote").raise_for_status()
            wait_for(lambda: client.get("/v1/models/current").json()["served"]["last_error"] is not None)
            before = seen[second.version]
            wait_for(lambda: seen[second.version] >= before + 5)
            current = client.get("/v1/models/current").json()
            assert current["promoted"]["version"] == broken.version
            assert current["served"]["version"] == second.version
            assert "tiny-broken" in current["served"]["last_error"]
            # Rollback: promote the first one again.
            client.post(f"/v1/models/{first.version}/promote").raise_for_status()
            wait_for(lambda: _served(client) == first.version)
    finally:
        stop.set()
        for worker in workers:
            worker.join(timeout=30)
    assert failures == []
    assert seen[first.version] > 0 and seen[second.version] > 0 and set(seen) <= {first.version, second.version}


def test_models_list_current_and_unknown_promotions(
    live_server: Callable[..., LiveServer], data_dir: Path, tiny_models: tuple[Checkpoint, Checkpoint]
) -> None:
    settings = make_settings(data_dir)
    register_model(settings, tiny_models[0])
    register_model(settings, tiny_models[1])
    server = live_server(settings)
    with server.client() as client:
        items = client.get("/v1/models").json()["items"]
        assert [(m["version"], m["status"]) for m in items] == [
            (tiny_models[1].version, "candidate"),
            (tiny_models[0].version, "promoted"),
        ]
        assert items[0]["preset"] == "tiny"
        current = client.get("/v1/models/current").json()
        assert current["promoted"]["version"] == tiny_models[0].version
        assert current["served"]["version"] == tiny_models[0].version and current["served"]["grid_size"] == 64
        missing = client.post("/v1/models/wm-404/promote")
        assert missing.status_code == 404 and missing.json()["type"] == "urn:pwm:problem:not-found"
        assert client.get("/v1/models", params={"kind": "pseudo-gt"}).json() == {"items": []}


def test_the_api_key_guards_mutating_calls_and_leaves_probes_open(
    live_server: Callable[..., LiveServer], data_dir: Path, tiny_models: tuple[Checkpoint, Checkpoint]
) -> None:
    settings = make_settings(data_dir, api_key=KEY)
    register_model(settings, tiny_models[0])
    server = live_server(settings)
    body = {"state": encode_b64_npy(partial_road()), "n": 1}
    with server.client() as client:
        for path in ("/healthz", "/readyz", "/metrics", "/v1/models", "/v1/training"):
            assert client.get(path).status_code == 200, path
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"X-API-Key": KEY + "x"}, {"Authorization": KEY}):
            refused = client.post("/v1/sample", json=body, headers=headers)
            assert refused.status_code == 401, headers
            assert refused.headers["content-type"].startswith("application/problem+json")
            assert refused.headers["www-authenticate"].startswith("Bearer")
        assert client.post("/v1/training/trigger").status_code == 401
        assert client.post(f"/v1/models/{tiny_models[0].version}/promote").status_code == 401
        assert client.post("/v1/logs", content=b"x").status_code == 401
        assert client.post("/v1/sample", json=body, headers={"Authorization": f"Bearer {KEY}"}).status_code == 200
        assert client.post("/v1/sample", json=body, headers={"X-API-Key": KEY}).status_code == 200


def test_training_trigger_queues_one_pending_round_and_state_reports_it(
    live_server: Callable[..., LiveServer], data_dir: Path, db_url: str
) -> None:
    server = live_server(make_settings(data_dir, database_url=db_url))
    with server.client() as client:
        idle = client.get("/v1/training").json()
        assert idle["state"] == "idle" and idle["active"] is None and idle["queued"] == 0
        first = client.post("/v1/training/trigger")
        assert first.status_code == 202 and first.json()["status"] == "queued"
        again = client.post("/v1/training/trigger")
        assert again.status_code == 200 and again.json()["job_id"] == first.json()["job_id"]
        state = client.get("/v1/training").json()
        assert state["state"] == "queued" and state["queued"] == 1
        assert state["active"]["job_id"] == first.json()["job_id"] and state["active"]["reason"] == "manual"
        assert [job["job_id"] for job in state["history"]] == [first.json()["job_id"]]


def test_a_running_round_shows_its_progress_and_a_new_trigger_queues_the_next(
    live_server: Callable[..., LiveServer], data_dir: Path
) -> None:
    from replay.db import make_engine, session_factory
    from service.jobs import JobQueue

    settings = make_settings(data_dir)
    server = live_server(settings)
    engine = make_engine(settings.resolved_database_url)
    queue = JobQueue(session_factory(engine))
    with server.client() as client:
        job_id = client.post("/v1/training/trigger").json()["job_id"]
        job = queue.claim("worker-1", ["pseudo-gt"], lease_s=60)
        assert job is not None and job.id == job_id
        queue.heartbeat(job.id, "worker-1", {"round": 2, "step": 40, "steps": 200, "losses": {"total": 1.25}})
        state = client.get("/v1/training").json()
        assert state["state"] == "running"
        active = state["active"]
        assert (active["round"], active["step"], active["steps"]) == (2, 40, 200)
        assert active["losses"] == {"total": 1.25} and active["worker"] == "worker-1"
        # One round at a time: a trigger during a round answers with that round.
        during = client.post("/v1/training/trigger")
        assert during.status_code == 200 and during.json()["job_id"] == job_id
        assert client.get("/v1/training").json()["queued"] == 0
        assert active["kind"] == "pseudo-gt"
        metrics = client.get("/metrics").text
        assert 'pwm_training_jobs{status="running"} 1.0' in metrics
        assert "pwm_training_step 40.0" in metrics
    engine.dispose()


@pytest.mark.parametrize("path", ["/v1/logs/0", "/v1/logs/abc", "/v1/nothing-here"])
def test_bad_paths_are_problems(live_server: Callable[..., LiveServer], path: str) -> None:
    server = live_server()
    with server.client() as client:
        answer = client.get(path)
    assert answer.status_code in (404, 422)
    assert answer.headers["content-type"].startswith("application/problem+json")


def test_metrics_count_requests_by_route_template_and_samples_served(
    live_server: Callable[..., LiveServer], data_dir: Path, tiny_models: tuple[Checkpoint, Checkpoint]
) -> None:
    settings = make_settings(data_dir)
    register_model(settings, tiny_models[0])
    server = live_server(settings)
    with server.client() as client:
        for _ in range(3):
            assert client.post("/v1/sample", json={"state": encode_b64_npy(partial_road()), "n": 2}).status_code == 200
        client.get("/v1/models/current")
        text = client.get("/metrics").text
    assert "pwm_samples_served_total 6.0" in text
    assert 'pwm_http_request_duration_seconds_count{method="POST",route="/v1/sample",status="200"} 3.0' in text
    assert 'route="/v1/models/current"' in text
    assert "pwm_sample_batch_samples_count" in text
    assert f'pwm_model_info{{preset="tiny",version="{tiny_models[0].version}"}} 1.0' in text
