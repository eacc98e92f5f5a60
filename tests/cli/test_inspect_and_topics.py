"""``pwm inspect`` and the topic flags (``--topic``, ``--pose-topic``, ``--extrinsics``) through the real CLI:
the report, its JSON, the real HDL-64 scans, refusals as one line with exit code 2, and the short-drive warning."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from pydantic import ValidationError

from cli import main
from perception.frames import Extrinsics
from service.ingestion import get_ingest_config
from service.settings import load_settings
from tests.perception.mcap_fixtures import LIDAR_TOPIC, ODOM_TOPIC, cloud_columns, straight_poses, write_pointcloud2_log
from tests.perception.test_ingest import write_drive
from tests.perception.test_topics import GPS_TOPIC, write_two_pose_log


def _one_error_line(err: str, command: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"pwm {command}: error:"), err
    return lines[0]


def test_pwm_inspect_prints_the_topics_the_choice_and_the_length(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write_pointcloud2_log(tmp_path / "drive.mcap", [cloud_columns(200, i) for i in range(6)],
                                 poses=straight_poses(6, 1.0))  # fmt: skip
    var = ["--data-dir", str(tmp_path / "var")]
    assert main([*var, "inspect", str(path)]) == 0
    text = capsys.readouterr().out
    assert f"  {LIDAR_TOPIC}  sensor_msgs/msg/PointCloud2 (cdr)  6 msgs  10 Hz  frame lidar" in text
    assert "fields x,y,z,intensity,label  200 points  per-point labels" in text
    assert f"cloud topic: {LIDAR_TOPIC} (the only point-cloud topic)" in text
    assert f"pose topic: {ODOM_TOPIC} (the only pose topic)" in text
    assert f"odometry: KISS-ICP on the clouds (--poses log reads {ODOM_TOPIC} instead)" in text
    assert "length: too short for the geometry: 5.0 m of path" in text and "at least 35 m" in text
    assert main([*var, "inspect", str(path), "--past-m", "2", "--future-m", "2", "--poses", "log", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["odometry"] == f"the log's poses on {ODOM_TOPIC}"
    assert report["chosen_cloud"] == LIDAR_TOPIC and report["length"]["enough"] is True
    assert report["length"]["needed_m"] == 4.0 and report["length"]["path_m"] == pytest.approx(5.0)


def test_pwm_inspect_on_the_real_scans_measures_the_path_and_says_they_are_short(
    tmp_path: Path, kitti_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """22 HDL-64 scans (about 17 m, no poses): KISS-ICP measures the path; the default 35 m is not covered."""
    log = tmp_path / "kitti22.mcap"
    var = ["--data-dir", str(tmp_path / "var")]
    assert main([*var, "convert", str(kitti_dir), "--format", "pcd", "--out", str(log)]) == 0
    capsys.readouterr()
    assert main([*var, "inspect", str(log), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["chosen_cloud"] == "/lidar/points" and report["chosen_pose"] is None and not report["labelled"]
    length = report["length"]
    assert length["source"] == "kiss-icp" and length["enough"] is False and 12.0 < length["path_m"] < 22.0
    assert "record a drive of at least 35 m" in length["message"]


def test_a_missing_pose_topic_or_bad_extrinsics_is_one_line_and_exit_2_with_nothing_stored(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from service.runtime import open_runtime

    path = write_two_pose_log(tmp_path / "two_poses.mcap", n=3)
    var = tmp_path / "var"
    quiet = ["--data-dir", str(var), "--log-level", "WARNING"]
    assert main([*quiet, "ingest", str(path), "--pose-topic", "/odom"]) == 2
    line = _one_error_line(capsys.readouterr().err, "ingest")
    assert "'/odom' is not a pose topic" in line and f"pose topics: {GPS_TOPIC}, {ODOM_TOPIC}" in line
    assert main([*quiet, "ingest", str(path), "--poses", "log"]) == 2
    line = _one_error_line(capsys.readouterr().err, "ingest")
    assert f"choose one with --pose-topic: {GPS_TOPIC}, {ODOM_TOPIC}" in line
    assert main([*quiet, "ingest", str(path), "--extrinsics", "1,2,3"]) == 2
    assert "six numbers x,y,z,roll,pitch,yaw" in _one_error_line(capsys.readouterr().err, "ingest")
    assert main([*quiet, "evaluate", "--pose-topic", ODOM_TOPIC]) == 2
    assert "--pose-topic needs --log" in _one_error_line(capsys.readouterr().err, "evaluate")
    with open_runtime(load_settings(data_dir=var)) as rt:
        assert rt.buffer.ids() == []


def test_pwm_ingest_warns_on_stderr_when_the_drive_is_shorter_than_the_windows(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, _, _ = write_drive(tmp_path / "short.mcap", n_frames=12)  # about 11 m against the default 35 m
    code = main(["--data-dir", str(tmp_path / "var"), "--log-level", "WARNING", "ingest", str(path), "--poses",
                 "log", "--out-dir", str(tmp_path / "npz")])  # fmt: skip
    captured = capsys.readouterr()
    assert code == 0 and "too_short, 0 samples" in captured.out
    [warning] = captured.err.strip().splitlines()
    assert warning.startswith("pwm ingest: warning: short.mcap made no sample: the drive's path (11.1 m)")
    assert "record a drive of at least 35 m" in warning and "--past-m / --future-m" in warning


def test_the_topic_settings_reach_ingestion_and_bad_extrinsics_stop_start_up(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("PWM_PERCEPTION__POSE_TOPIC", GPS_TOPIC)
    monkeypatch.setenv("PWM_PERCEPTION__EXTRINSICS", "0, 0, 1.8, 0, 0, 180")
    settings = load_settings(data_dir=tmp_path / "var", perception={"topic": LIDAR_TOPIC})
    config = get_ingest_config(settings)
    assert (config.topic, config.pose_topic) == (LIDAR_TOPIC, GPS_TOPIC)
    assert (
        config.extrinsics == Extrinsics(z=1.8, yaw=180.0) and settings.perception.extrinsics == "0, 0, 1.8, 0, 0, 180"
    )
    monkeypatch.setenv("PWM_PERCEPTION__EXTRINSICS", "0,0,1.8")
    with pytest.raises(ValidationError, match="six numbers"):
        load_settings(data_dir=tmp_path / "var")
    assert main(["--data-dir", str(tmp_path / "var"), "inspect", str(tmp_path / "absent.mcap")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("pwm: error: invalid setting perception.extrinsics") and "six numbers" in err
