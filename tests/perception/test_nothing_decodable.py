"""Issue 17, item 6: a log that yields no valid point cloud is refused with the reasons (``pwm ingest`` exits 2),
and one where some frames were skipped for a defect is ``partial`` with counts per reason, never ``ok``."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cli import main
from perception.grid import GridSpec
from perception.ingest import IngestConfig, ingest_log
from perception.rosmsg import pointcloud2_message
from replay.buffer import ReplayBuffer
from service.settings import load_settings
from tests.perception.mcap_fixtures import T0_NS, cloud_columns, write_pointcloud2_log
from tests.perception.test_ingest import Scene

CONFIG = IngestConfig(grid=GridSpec(64, 80.0), odometry="log", past_m=5.0, future_m=5.0, stride_m=2.0)


def malformed_clouds() -> list[dict[str, Any]]:
    """The five malformed clouds of the issue, as PointCloud2 messages or column dicts the writer encodes."""
    short = pointcloud2_message(cloud_columns(100, 0), T0_NS)
    short.update(width=150, row_step=150 * int(short["point_step"]))  # data shorter than height * row_step
    narrow = pointcloud2_message(cloud_columns(100, 1), T0_NS)
    narrow.update(point_step=8, row_step=8 * 200, width=200, data=bytes(narrow["data"])[: 8 * 200])
    no_xyz = {k: v for k, v in cloud_columns(100, 2).items() if k not in ("x", "y", "z")}
    no_xyz["a"] = np.zeros(100, dtype=np.float32)
    not_finite = cloud_columns(100, 3)
    not_finite["x"][:50], not_finite["x"][50:] = np.nan, np.inf
    one_point = cloud_columns(1, 4)
    return [short, narrow, no_xyz, not_finite, one_point]


def test_a_log_of_only_malformed_clouds_is_refused_with_the_reasons(tmp_path: Path) -> None:
    path = write_pointcloud2_log(tmp_path / "garbage.mcap", malformed_clouds())
    # No pose topic in this log, so KISS-ICP: a named pose source the log lacks is refused before any cloud is read.
    run = ingest_log(path, replace(CONFIG, odometry="kiss-icp"))
    assert list(run) == []
    report = run.report
    assert report.status == "refused" and report.frames_used == 0 and report.samples == 0
    assert report.frames_read == 5
    assert report.frames_skipped == {"invalid_point_cloud": 3, "too_few_points": 2}
    assert report.error is not None
    assert report.error.startswith(
        "no valid point cloud in 5 frames (skipped: invalid_point_cloud 3, too_few_points 2)"
    )
    assert report.points_dropped == {"invalid_coordinates": 100}


def _drive_with(bad: dict[int, dict[str, Any]], n: int = 30) -> tuple[list[Any], list[Any]]:
    scene = Scene(seed=5, length_m=n)
    poses = [scene.pose(float(i)) for i in range(n)]
    clouds: list[Any] = [bad.get(i, scene.scan(pose)) for i, pose in enumerate(poses)]
    return clouds, poses


def test_a_log_with_some_malformed_clouds_is_partial_with_counts_per_reason(tmp_path: Path) -> None:
    garbage = malformed_clouds()
    clouds, poses = _drive_with({3: garbage[0], 9: garbage[2], 15: garbage[4]})
    path = write_pointcloud2_log(tmp_path / "some.mcap", clouds, poses=poses)
    run = ingest_log(path, CONFIG)
    samples = list(run)
    report = run.report
    assert samples and report.samples == len(samples)
    assert report.frames_skipped == {"invalid_point_cloud": 2, "too_few_points": 1}
    assert report.status == "partial" and report.frames_used == 27 and report.frames_read == 30
    assert report.error == "frames skipped: invalid_point_cloud 2, too_few_points 1"


def test_standing_still_is_no_defect(tmp_path: Path) -> None:
    scene = Scene(seed=6, length_m=30)
    xs = [float(i) for i in range(10)] + [9.0] * 5 + [float(i) for i in range(10, 20)]
    poses = [scene.pose(x) for x in xs]
    path = write_pointcloud2_log(tmp_path / "stop.mcap", [scene.scan(p) for p in poses], poses=poses)
    run = ingest_log(path, CONFIG)
    list(run)
    assert run.report.frames_skipped == {"stationary": 5} and run.report.status == "ok" and run.report.error is None


def test_pwm_ingest_refuses_a_garbage_log_with_exit_code_2(
    tmp_path: Path, data_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write_pointcloud2_log(tmp_path / "garbage.mcap", malformed_clouds())
    config = data_dir / "pwm.yaml"
    config.write_text(json.dumps({"data_dir": str(data_dir), "perception": {"poses": "kiss-icp"}}))
    code = main(["--config", str(config), "ingest", str(path)])
    captured = capsys.readouterr()
    assert code == 2 and captured.out == ""
    # The warnings logged per skipped message go to stderr too; the error itself is one line.
    (line,) = [text for text in captured.err.splitlines() if text.startswith("pwm ingest: error:")]
    assert line.startswith("pwm ingest: error: garbage.mcap refused: no valid point cloud in 5 frames")
    with ReplayBuffer(load_settings(config).resolved_database_url, data_dir / "blobs") as buffer:
        (record,) = buffer.logs()
        assert record.status == "refused" and record.error is not None and "invalid_point_cloud 3" in record.error
        assert record.info["status"] == "refused" and record.info["stored"] == 0


def test_pwm_ingest_with_poses_from_a_log_that_has_none_says_so_and_stores_nothing(
    tmp_path: Path, data_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write_pointcloud2_log(tmp_path / "no-poses.mcap", [cloud_columns(200, i) for i in range(3)])
    code = main(["--data-dir", str(data_dir), "ingest", str(path), "--poses", "log"])
    (line,) = [text for text in capsys.readouterr().err.splitlines() if text.startswith("pwm ingest: error:")]
    assert code == 2
    assert "--poses log needs a pose topic, and this log has none" in line and "--poses kiss-icp" in line
    with ReplayBuffer(load_settings(data_dir=data_dir).resolved_database_url, data_dir / "blobs") as buffer:
        assert buffer.ids() == []
