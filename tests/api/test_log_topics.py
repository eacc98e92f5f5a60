"""POST /v1/logs?topic=&pose_topic=: named topics are checked against the log at the door (a 422 problem naming
the log's topics, nothing stored) and reach the worker's ingestion through the job."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from tests.api.conftest import LiveServer, make_settings
from tests.perception.mcap_fixtures import LIDAR_TOPIC, ODOM_TOPIC, cloud_columns, straight_poses, write_pointcloud2_log

REAR = "/lidar/rear"


def _two_cloud_log(tmp_path: Path) -> bytes:
    path = write_pointcloud2_log(tmp_path / "two.mcap", [cloud_columns(100, i) for i in range(3)],
                                 poses=straight_poses(3), extra_cloud_topics=(REAR,))  # fmt: skip
    return path.read_bytes()


def _stored(data_dir: Path) -> list[Path]:
    uploads = data_dir / "uploads"
    return sorted(p for p in uploads.rglob("*") if p.is_file()) if uploads.exists() else []


def test_a_named_topic_the_log_lacks_is_a_422_problem_listing_its_topics(
    live_server: Callable[..., LiveServer], data_dir: Path, tmp_path: Path
) -> None:
    data = _two_cloud_log(tmp_path)
    server = live_server(make_settings(data_dir))
    with server.client() as client:
        for params, expected in (
            ({"topic": "/lidar/top"}, f"topics: {LIDAR_TOPIC} (sensor_msgs/msg/PointCloud2)"),
            ({"topic": LIDAR_TOPIC, "pose_topic": "/gps"}, f"pose topics: {ODOM_TOPIC}"),
            ({"pose_topic": ODOM_TOPIC}, f"choose one with --topic: {LIDAR_TOPIC}, {REAR}"),
        ):
            answer = client.post("/v1/logs", params=params, content=data, headers={"X-Filename": "two.mcap"})
            assert answer.status_code == 422, answer.text
            assert answer.headers["content-type"].startswith("application/problem+json")
            problem = answer.json()
            assert problem["type"].endswith("invalid-log") and expected in problem["detail"]
        assert client.get("/v1/logs").json()["total"] == 0
        schema = client.get("/openapi.json").json()["paths"]["/v1/logs"]["post"]
        assert {p["name"] for p in schema["parameters"]} >= {"topic", "pose_topic"}
    assert _stored(data_dir) == []


def test_the_named_topics_travel_with_the_upload_to_the_workers_ingestion(
    live_server: Callable[..., LiveServer], data_dir: Path, tmp_path: Path
) -> None:
    from service.assembly import build_worker

    settings = make_settings(data_dir)
    settings = settings.model_copy(
        update={"perception": settings.perception.model_copy(update={"poses": "log", "past_m": 0.5, "future_m": 0.5})}
    )
    server = live_server(settings)
    with server.client() as client:
        answer = client.post(
            "/v1/logs",
            params={"topic": REAR, "pose_topic": ODOM_TOPIC},
            files={"file": ("two.mcap", _two_cloud_log(tmp_path), "application/octet-stream")},
        )
        assert answer.status_code == 202, answer.text
        accepted = answer.json()
    worker, runtime = build_worker(settings, name="topics", policy=False)
    try:
        job = runtime.queue.find("ingest", "log_id", accepted["log_id"])
        assert job is not None and (job.payload["topic"], job.payload["pose_topic"]) == (REAR, ODOM_TOPIC)
        assert worker.run(until_idle=True) == 1  # the one ingest job, done
        # Without the topics this log (two cloud topics) would fail as ambiguous; with them it is read.
        [record] = runtime.buffer.logs()
        assert record.info is not None and record.info["topic"] == REAR and record.info["frames_read"] == 3
        assert record.status in ("ok", "partial", "too_short") and record.path_length_m > 0
    finally:
        runtime.close()
