"""Choosing the cloud and pose topics (named, the only one, or refused naming the candidates), explicit extrinsics,
and ``inspect_log``'s account of a log: real MCAP files written with the official writers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from perception.errors import AmbiguousTopicError, InvalidExtrinsicsError, NoPoseTopicError
from perception.frames import Extrinsics, parse_extrinsics
from perception.ingest import IngestConfig, ingest_log
from perception.inspect import inspect_log
from perception.reader import open_log
from perception.rosmsg import (
    POINTCLOUD2,
)
from tests.perception.mcap_fixtures import (
    LIDAR_TOPIC,
    ODOM_TOPIC,
    cloud_columns,
    straight_poses,
    write_pointcloud2_log,
)

GPS_TOPIC = "/gps/odom"


def write_two_pose_log(path: Path, n: int = 5, step_m: float = 0.8) -> Path:
    """One cloud topic and two odometry topics: the ground truth driving ``step_m`` per frame, a GPS at twice that."""
    clouds = [cloud_columns(200, i) for i in range(n)]
    gps = straight_poses(n, 2 * step_m)
    return write_pointcloud2_log(path, clouds, poses=straight_poses(n, step_m), extra_pose_topics={GPS_TOPIC: gps})


def test_two_pose_topics_are_refused_where_poses_localise_and_not_guessed_otherwise(tmp_path: Path) -> None:
    path = write_two_pose_log(tmp_path / "two_poses.mcap")
    with pytest.raises(AmbiguousTopicError, match="--pose-topic") as info:
        open_log(path, poses_required=True)
    assert f"{GPS_TOPIC}, {ODOM_TOPIC}" in str(info.value)
    with open_log(path) as reader:  # KISS-ICP localises: no ground truth rather than a guessed one
        assert reader.odometry_topic is None
        assert all(frame.gt_pose is None for frame in reader)
    with open_log(path, odometry_topic=GPS_TOPIC, poses_required=True) as reader:
        frames = list(reader)
    assert reader.odometry_topic == GPS_TOPIC and reader.choice.pose_reason == "named with --pose-topic"
    assert frames[3].gt_pose is not None and frames[3].gt_pose[0, 3] == pytest.approx(2 * 3 * 0.8)


def test_ingestion_reads_the_named_pose_topic(tmp_path: Path) -> None:
    path = write_two_pose_log(tmp_path / "two_poses.mcap", n=6)
    config = IngestConfig(odometry="log", past_m=1.0, future_m=1.0, min_points=10)
    with pytest.raises(AmbiguousTopicError, match="--pose-topic"):
        ingest_log(path, config)
    lengths = {}
    for topic in (ODOM_TOPIC, GPS_TOPIC):
        with ingest_log(path, IngestConfig(**{**config.__dict__, "pose_topic": topic})) as run:
            list(run)
        lengths[topic] = run.report.path_length_m
    assert lengths[ODOM_TOPIC] == pytest.approx(5 * 0.8) and lengths[GPS_TOPIC] == pytest.approx(2 * 5 * 0.8)


def test_a_missing_pose_topic_is_refused_naming_the_pose_topics(tmp_path: Path) -> None:
    path = write_two_pose_log(tmp_path / "two_poses.mcap", n=2)
    with pytest.raises(NoPoseTopicError) as info:
        open_log(path, odometry_topic="/odom")
    assert "'/odom' is not a pose topic" in str(info.value) and f"pose topics: {GPS_TOPIC}, {ODOM_TOPIC}" in str(
        info.value
    )
    no_poses = write_pointcloud2_log(tmp_path / "clouds.mcap", [cloud_columns(100, 0)])
    with pytest.raises(NoPoseTopicError, match="--poses log needs a pose topic.*--poses kiss-icp"):
        open_log(no_poses, poses_required=True)


def test_extrinsics_parse_and_place_every_cloud(tmp_path: Path) -> None:
    mount = parse_extrinsics(" 1.5, 0, 1.8, 0, 0, 90 ")
    assert mount == Extrinsics(1.5, 0.0, 1.8, 0.0, 0.0, 90.0) and str(mount) == "1.5,0,1.8,0,0,90"
    np.testing.assert_allclose(mount.matrix()[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    # Roll, pitch and yaw compose as ROS's fixed axes: R = Rz(yaw) Ry(pitch) Rx(roll).
    tilted = Extrinsics(roll=90.0, yaw=90.0).matrix()[:3, :3]
    np.testing.assert_allclose(tilted @ [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], atol=1e-12)
    for bad in ("1,2,3", "1,2,3,4,5,x", "1,2,3,4,5,nan", ""):
        with pytest.raises(InvalidExtrinsicsError, match="six numbers x,y,z,roll,pitch,yaw"):
            parse_extrinsics(bad)
    columns = cloud_columns(100, 3)
    path = write_pointcloud2_log(tmp_path / "mounted.mcap", [columns])
    with open_log(path, extrinsics=mount) as reader:
        (frame,) = list(reader)
    raw = np.stack([columns["x"], columns["y"], columns["z"]], axis=1).astype(np.float64)
    np.testing.assert_allclose(frame.points, np.stack([1.5 - raw[:, 1], raw[:, 0], raw[:, 2] + 1.8], axis=1))


def test_inspect_lists_topics_fields_rates_and_the_choice(tmp_path: Path) -> None:
    path = write_pointcloud2_log(tmp_path / "drive.mcap", [cloud_columns(300, i) for i in range(11)], hz=10.0,
                                 poses=straight_poses(11, 0.8))  # fmt: skip
    short = inspect_log(path, IngestConfig())
    cloud = next(t for t in short.topics if t.topic == LIDAR_TOPIC)
    assert (cloud.kind, cloud.schema_name, cloud.encoding, cloud.messages) == ("cloud", POINTCLOUD2, "cdr", 11)
    assert cloud.rate_hz == pytest.approx(10.0) and cloud.frame_id == "lidar" and cloud.points == 300
    assert cloud.point_fields == ["x", "y", "z", "intensity", "label"] and cloud.labels and short.labelled
    pose = next(t for t in short.topics if t.topic == ODOM_TOPIC)
    assert pose.kind == "pose" and pose.frame_id == "odom" and pose.path_length_m == pytest.approx(8.0)
    assert (short.chosen_cloud, short.cloud_reason) == (LIDAR_TOPIC, "the only point-cloud topic")
    assert (short.chosen_pose, short.pose_reason) == (ODOM_TOPIC, "the only pose topic")
    assert short.duration_s == pytest.approx(1.0) and short.status == "ok" and short.tf_edges == []
    assert "no tf in the log" in short.placement and "--extrinsics" in short.placement
    # 8 m of path against the default 10 m + 25 m: too short, with the length needed and what to do.
    assert short.length.enough is False and short.length.source == "poses" and short.length.needed_m == 35.0
    assert "8.0 m of path" in short.length.message and "at least 35 m" in short.length.message
    assert "--past-m / --future-m" in short.length.message
    fits = inspect_log(path, IngestConfig(past_m=3.0, future_m=4.0, extrinsics=Extrinsics(z=1.8)))
    assert fits.length.enough is True and fits.length.message.startswith("long enough: 8.0 m")
    assert fits.placement.startswith("--extrinsics 0,0,1.8,0,0,0")


def test_inspect_reports_an_open_choice_and_refuses_a_missing_named_topic(tmp_path: Path) -> None:
    path = write_pointcloud2_log(tmp_path / "two.mcap", [cloud_columns(50, 0)] * 2, extra_cloud_topics=("/lidar/rear",))
    both = inspect_log(path, IngestConfig(), measure_path=False)
    assert both.chosen_cloud is None and both.cloud_reason.startswith("ambiguous: pass --topic")
    assert f"{LIDAR_TOPIC}, /lidar/rear" in both.cloud_reason and both.clouds == [LIDAR_TOPIC, "/lidar/rear"]
    assert both.length.enough is None and both.length.path_m is None
    named = inspect_log(path, IngestConfig(topic="/lidar/rear"), measure_path=False)
    assert (named.chosen_cloud, named.cloud_reason) == ("/lidar/rear", "named with --topic")
    two_poses = inspect_log(write_two_pose_log(tmp_path / "p.mcap"), IngestConfig(odometry="log"), measure_path=False)
    assert two_poses.chosen_pose is None and two_poses.pose_reason.startswith("ambiguous: pass --pose-topic")
    with pytest.raises(NoPoseTopicError, match="/nope"):
        inspect_log(path, IngestConfig(pose_topic="/nope"))
