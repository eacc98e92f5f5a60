"""POST /v1/logs end to end: raw and multipart uploads, deduplication, status, and every refusal leaving nothing."""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path

import httpx
import pytest

from tests.api.conftest import LiveServer, make_settings
from tests.service.mcap_files import declared_bomb_bytes, ratio_bomb_bytes, small_mcap_bytes

KEY = "upload-key"


def _stored_files(settings_dir: Path) -> list[Path]:
    uploads = settings_dir / "uploads"
    return sorted(p for p in uploads.rglob("*") if p.is_file()) if uploads.exists() else []


@pytest.fixture
def server(live_server: Callable[..., LiveServer], data_dir: Path) -> LiveServer:
    return live_server(make_settings(data_dir, max_upload_bytes=50_000))


def test_a_raw_upload_is_stored_registered_and_queued_once(
    live_server: Callable[..., LiveServer], data_dir: Path, db_url: str
) -> None:
    server = live_server(make_settings(data_dir, database_url=db_url, max_upload_bytes=50_000))
    data = small_mcap_bytes(messages=40, seed=1)
    with server.client() as client:
        answer = client.post(
            "/v1/logs",
            content=data,
            headers={"Content-Type": "application/octet-stream", "X-Filename": "../../drive-1.mcap"},
        )
        assert answer.status_code == 202, answer.text
        accepted = answer.json()
        assert accepted["sha256"] == hashlib.sha256(data).hexdigest() and accepted["size_bytes"] == len(data)
        assert accepted["duplicate"] is False and answer.headers["location"] == f"/v1/logs/{accepted['log_id']}"
        again = client.post("/v1/logs", content=data, headers={"Content-Type": "application/x-mcap"}).json()
        assert (again["log_id"], again["job_id"], again["duplicate"]) == (accepted["log_id"], accepted["job_id"], True)
        status = client.get(accepted["status_url"]).json()
        assert status["original_name"] == "drive-1.mcap" and status["status"] == "queued"
        assert status["job_id"] == accepted["job_id"] and status["job_status"] == "queued"
        assert status["samples"] == 0 and status["progress"] == 0
        listing = client.get("/v1/logs").json()
        assert listing["total"] == 1 and [item["id"] for item in listing["items"]] == [accepted["log_id"]]
    assert _stored_files(data_dir) == [data_dir / "uploads" / f"{accepted['sha256']}.mcap"]


def test_a_multipart_upload_gives_the_same_log_as_the_raw_bytes(server: LiveServer, data_dir: Path) -> None:
    data = small_mcap_bytes(messages=30, seed=2)
    with server.client() as client:
        multipart = client.post(
            "/v1/logs", files={"file": ("run-7.mcap", data, "application/octet-stream")}, data={"note": "x"}
        )
        assert multipart.status_code == 202, multipart.text
        raw = client.post("/v1/logs", content=data, headers={"Content-Type": "application/octet-stream"})
        assert raw.json()["log_id"] == multipart.json()["log_id"] and raw.json()["duplicate"] is True
        assert client.get(multipart.json()["status_url"]).json()["original_name"] == "run-7.mcap"
        other = client.post("/v1/logs", files={"file": ("b.mcap", small_mcap_bytes(seed=3))}).json()
        assert other["log_id"] != multipart.json()["log_id"]
        assert client.get("/v1/logs").json()["total"] == 2


def _problem(answer: httpx.Response, status: int) -> str:
    assert answer.status_code == status, answer.text
    assert answer.headers["content-type"].startswith("application/problem+json")
    body = answer.json()
    assert body["status"] == status and body["instance"] == "/v1/logs"
    return str(body["type"])


@pytest.mark.parametrize(
    ("content", "content_type", "status", "slug"),
    [
        (small_mcap_bytes(messages=2000), "application/octet-stream", 413, "upload-too-large"),
        (b"PK\x03\x04" + b"\0" * 5000, "application/octet-stream", 422, "invalid-upload"),
        (small_mcap_bytes()[:-200], "application/octet-stream", 422, "invalid-upload"),
        (b"", "application/octet-stream", 422, "invalid-upload"),
        (declared_bomb_bytes(), "application/octet-stream", 422, "invalid-upload"),
        (ratio_bomb_bytes(8 * 2**20), "application/octet-stream", 422, "invalid-upload"),
        (small_mcap_bytes(), "image/png", 415, "unsupported-media-type"),
        (small_mcap_bytes(), "application/json", 415, "unsupported-media-type"),
    ],
    ids=["too-large", "not-mcap", "truncated", "empty", "declared-bomb", "ratio-bomb", "png", "json"],
)
def test_refused_uploads_are_problems_and_leave_nothing(
    server: LiveServer, data_dir: Path, content: bytes, content_type: str, status: int, slug: str
) -> None:
    with server.client() as client:
        assert (
            _problem(client.post("/v1/logs", content=content, headers={"Content-Type": content_type}), status)
            == f"urn:pwm:problem:{slug}"
        )
        assert client.get("/v1/logs").json()["total"] == 0
        assert client.get("/healthz").status_code == 200
        # The server keeps accepting good logs after a refusal.
        good = client.post("/v1/logs", content=small_mcap_bytes(seed=9), headers={"Content-Type": "application/x-mcap"})
        assert good.status_code == 202
    assert [p.name for p in _stored_files(data_dir)] == [f"{good.json()['sha256']}.mcap"]


def test_a_multipart_body_cut_short_is_refused(server: LiveServer, data_dir: Path) -> None:
    data = small_mcap_bytes(seed=4)
    boundary = "pwmboundary"
    body = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="a.mcap"\r\n'
        "Content-Type: application/octet-stream\r\n\r\n"
    ).encode() + data  # no closing boundary
    with server.client() as client:
        answer = client.post(
            "/v1/logs", content=body, headers={"Content-Type": f"multipart/form-data; boundary={boundary}"}
        )
        assert _problem(answer, 422) == "urn:pwm:problem:invalid-upload"
        assert "truncated" in answer.json()["detail"]
        no_file = client.post("/v1/logs", files={"other": ("a.mcap", data)})
        assert _problem(no_file, 422) == "urn:pwm:problem:invalid-upload"
    assert _stored_files(data_dir) == []


def test_an_unknown_log_is_a_404_problem(server: LiveServer) -> None:
    with server.client() as client:
        answer = client.get("/v1/logs/999")
    assert answer.status_code == 404 and answer.json()["type"] == "urn:pwm:problem:not-found"


def test_uploads_need_the_api_key_when_one_is_set(live_server: Callable[..., LiveServer], data_dir: Path) -> None:
    server = live_server(make_settings(data_dir, api_key=KEY))
    data = small_mcap_bytes(seed=5)
    with server.client() as client:
        assert client.post("/v1/logs", content=data).status_code == 401
        assert client.post("/v1/logs", content=data, headers={"X-API-Key": KEY}).status_code == 202
        assert client.get("/v1/logs").status_code == 200  # reading stays open
    assert len(_stored_files(data_dir)) == 1


@pytest.fixture(scope="module")
def simulated_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from sim.log import SimConfig, simulate_log

    path = tmp_path_factory.mktemp("sim") / "drive.mcap"
    simulate_log(path, SimConfig(seed=1, duration_s=6, beams=16, columns=360, moving_cars=0, size_m=300))
    return path


def test_upload_then_ingestion_changes_the_statistics(
    live_server: Callable[..., LiveServer], data_dir: Path, simulated_log: Path
) -> None:
    from replay.buffer import ReplayBuffer
    from replay.db import make_engine, session_factory
    from service.ingestion import ingest_into_buffer
    from service.jobs import JobQueue

    settings = make_settings(data_dir)
    settings = settings.model_copy(
        update={
            "perception": settings.perception.model_copy(
                update={"past_m": 4.0, "future_m": 4.0, "memory_m": 15.0, "stride_m": 1.0, "odometry": "log"}
            )
        }
    )
    server = live_server(settings)
    data = simulated_log.read_bytes()
    with server.client() as client:
        before = client.get("/v1/replay/stats").json()
        assert before["samples"] == 0 and before["logs"] == 0
        accepted = client.post("/v1/logs", content=data, headers={"X-Filename": "drive.mcap"}).json()
        assert client.get("/v1/replay/stats").json()["logs"] == 1
        # The worker's part, done here: claim the ingest job and run it.
        engine = make_engine(settings.resolved_database_url)
        queue = JobQueue(session_factory(engine))
        job = queue.claim("test-worker", ["ingest"], lease_s=60)
        assert job is not None and job.id == accepted["job_id"] and job.payload["log_id"] == accepted["log_id"]
        buffer = ReplayBuffer(engine, settings.blob_dir)
        report = ingest_into_buffer(job.payload["path"], buffer, settings)
        queue.finish(job.id, "test-worker", {"samples": report.samples})
        assert report.samples > 0
        after = client.get("/v1/replay/stats").json()
        assert after["samples"] == report.samples and after["logs"] == 1 and after["bytes"] > 0
        status = client.get(accepted["status_url"]).json()
        assert status["status"] == "ok" and status["samples"] == report.samples and status["frames"] > 0
        assert status["job_status"] == "done" and status["progress"] == 1.0 and status["path_length_m"] > 0
        # The same log again: same ids, no new job, no duplicate samples.
        again = client.post("/v1/logs", content=data).json()
        assert (again["log_id"], again["job_id"], again["duplicate"]) == (accepted["log_id"], job.id, True)
        assert client.get("/v1/replay/stats").json()["samples"] == report.samples
        assert queue.claim("test-worker", ["ingest"], lease_s=60) is None
        metrics = client.get("/metrics").text
        assert f"pwm_replay_samples {float(report.samples)}" in metrics
        engine.dispose()


def test_a_client_that_vanishes_mid_upload_leaves_nothing(server: LiveServer, data_dir: Path) -> None:
    import socket

    from tests.api.conftest import wait_for

    data = small_mcap_bytes(messages=100, seed=8)
    head = (
        f"POST /v1/logs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/octet-stream\r\n"
        f"Content-Length: {len(data)}\r\n\r\n"
    ).encode()
    with socket.create_connection(("127.0.0.1", server.port)) as sock:
        sock.sendall(head + data[: len(data) // 2])
    with server.client() as client:

        def upload_finished() -> bool:
            return 'route="/v1/logs",status="499"' in client.get("/metrics").text

        wait_for(upload_finished)
        assert client.get("/v1/logs").json()["total"] == 0
    assert _stored_files(data_dir) == []
