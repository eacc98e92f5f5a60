"""Reading real MCAP files written with the official writers: ROS 2 PointCloud2, foxglove.PointCloud, topics,
ground-truth poses, streaming."""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer as RawWriter
from mcap_ros2.writer import Writer as Ros2Writer

from perception.errors import AmbiguousTopicError, InvalidLogError, NoPointCloudTopicError
from perception.reader import open_log
from perception.rosmsg import POINTCLOUD2, POINTCLOUD2_MSGDEF, pointcloud2_message, stamp
from tests.perception.mcap_fixtures import (
    LIDAR_TOPIC,
    ODOM_TOPIC,
    T0_NS,
    cloud_columns,
    straight_poses,
    write_foxglove_log,
    write_pointcloud2_log,
)


def test_pointcloud2_round_trip_with_labels_and_poses(tmp_path: Path) -> None:
    clouds = [cloud_columns(500, seed) for seed in range(6)]
    poses = straight_poses(6, step_m=0.8)
    path = write_pointcloud2_log(tmp_path / "drive.mcap", clouds, hz=10, poses=poses)
    with open_log(path) as reader:
        assert reader.topic == LIDAR_TOPIC
        assert reader.cloud_format == "ros2"
        assert reader.odometry_topic == ODOM_TOPIC
        assert reader.expected_frames == 6
        frames = list(reader)
        assert reader.status == "ok" and reader.error is None
    assert [f.index for f in frames] == list(range(6))
    assert [f.timestamp_ns for f in frames] == [T0_NS + i * 100_000_000 for i in range(6)]
    for frame, cloud, pose in zip(frames, clouds, poses, strict=True):
        assert frame.points.dtype == np.float64 and frame.points.shape == (500, 3)
        np.testing.assert_array_equal(frame.points, np.stack([cloud["x"], cloud["y"], cloud["z"]], axis=1))
        np.testing.assert_array_equal(frame.intensity, cloud["intensity"])
        # The instance id in the upper 16 bits is masked off; the semantic class stays.
        assert frame.labels is not None
        np.testing.assert_array_equal(frame.labels, cloud["label"] & 0xFFFF)
        assert set(np.unique(frame.labels)) <= {40, 44, 10, 50, 70}
        assert frame.gt_pose is not None
        np.testing.assert_allclose(frame.gt_pose, pose, atol=1e-12)
        assert frame.dropped_points == 0


def test_log_without_odometry_has_no_gt_pose(tmp_path: Path) -> None:
    path = write_pointcloud2_log(tmp_path / "plain.mcap", [cloud_columns(10, 0, labels=False)])
    with open_log(path) as reader:
        (frame,) = list(reader)
        assert reader.odometry_topic is None
    assert frame.gt_pose is None and frame.labels is None
    assert frame.intensity is not None


def test_foxglove_pointcloud_round_trip(tmp_path: Path) -> None:
    clouds = [cloud_columns(300, seed) for seed in range(3)]
    path = write_foxglove_log(tmp_path / "fox.mcap", clouds, topic="/velodyne")
    with open_log(path) as reader:
        assert reader.topic == "/velodyne" and reader.cloud_format == "foxglove"
        frames = list(reader)
    assert len(frames) == 3
    for frame, cloud in zip(frames, clouds, strict=True):
        np.testing.assert_array_equal(frame.points[:, 2], cloud["z"])
        assert frame.labels is not None
        # UINT32 is Foxglove code 5 (ROS's 5 is INT32): the label survives with the right type.
        np.testing.assert_array_equal(frame.labels, cloud["label"] & 0xFFFF)
    assert frames[1].timestamp_ns == T0_NS + 100_000_000


def test_several_point_cloud_topics_require_a_choice(tmp_path: Path) -> None:
    path = write_pointcloud2_log(
        tmp_path / "two.mcap", [cloud_columns(10, 0)], extra_cloud_topics=("/lidar/front", "/lidar/rear")
    )
    with pytest.raises(AmbiguousTopicError) as info:
        open_log(path)
    for topic in (LIDAR_TOPIC, "/lidar/front", "/lidar/rear"):
        assert topic in str(info.value)
    with open_log(path, topic="/lidar/rear") as reader:
        assert reader.topic == "/lidar/rear"
        assert len(list(reader)) == 1


def test_unknown_topic_lists_the_topics(tmp_path: Path) -> None:
    path = write_pointcloud2_log(tmp_path / "one.mcap", [cloud_columns(10, 0)], poses=straight_poses(1))
    with pytest.raises(NoPointCloudTopicError) as info:
        open_log(path, topic="/camera")
    assert LIDAR_TOPIC in str(info.value) and ODOM_TOPIC in str(info.value)
    with pytest.raises(InvalidLogError, match="not a pose topic"):
        open_log(path, odometry_topic="/nope")


def test_a_cloud_schema_in_an_unknown_encoding_is_refused_naming_it_and_nothing_is_stored(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A PointCloud2 channel whose message encoding no decoder reads (CBOR here): one line that names the topic,
    the schema and the encoding (not "no point-cloud topic" beside a PointCloud2 topic), exit 2, an empty buffer."""
    from cli import main
    from service.runtime import open_runtime
    from service.settings import load_settings

    path = tmp_path / "cbor.mcap"
    with path.open("wb") as stream:
        writer = RawWriter(stream)
        writer.start()
        schema = writer.register_schema(POINTCLOUD2, "ros2msg", POINTCLOUD2_MSGDEF.encode())
        channel = writer.register_channel(LIDAR_TOPIC, "cbor", schema)
        for i in range(5):
            writer.add_message(channel, log_time=T0_NS + i * 10**8, data=b"\xa1aab", publish_time=T0_NS + i * 10**8)
        writer.finish()
    with pytest.raises(NoPointCloudTopicError, match=rf"{LIDAR_TOPIC} \({POINTCLOUD2} in message encoding 'cbor'\)"):
        open_log(path)

    var = tmp_path / "var"
    assert main(["--data-dir", str(var), "--log-level", "WARNING", "ingest", str(path)]) == 2
    captured = capsys.readouterr()
    [line] = captured.err.strip().splitlines()
    assert line.startswith("pwm ingest: error:") and "'cbor'" in line and "as cdr" in line
    assert captured.out == ""
    with open_runtime(load_settings(data_dir=var)) as rt:
        assert rt.buffer.ids() == []
        [record] = rt.buffer.logs()  # the attempt is on record, with the reason
        assert record.status == "failed" and "'cbor'" in (record.error or "")


def test_pose_stamped_is_read_as_ground_truth(tmp_path: Path) -> None:
    pose_msgdef = (
        "std_msgs/Header header\ngeometry_msgs/Pose pose\n"
        + "=" * 80
        + "\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
        + "=" * 80
        + "\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
        + "=" * 80
        + "\nMSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n"
        + "=" * 80
        + "\nMSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"
        + "=" * 80
        + "\nMSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"
    )
    path = tmp_path / "pose.mcap"
    with path.open("wb") as stream:
        writer = Ros2Writer(stream)
        cloud_schema = writer.register_msgdef(POINTCLOUD2, POINTCLOUD2_MSGDEF)
        pose_schema = writer.register_msgdef("geometry_msgs/msg/PoseStamped", pose_msgdef)
        for i in range(3):
            t = T0_NS + i * 100_000_000
            writer.write_message(LIDAR_TOPIC, cloud_schema, pointcloud2_message(cloud_columns(5, i), t), log_time=t)
            # Yaw 90 degrees about z, 2 m per frame along y.
            pose = {
                "header": {"stamp": stamp(t), "frame_id": "map"},
                "pose": {
                    "position": {"x": 0.0, "y": 2.0 * i, "z": 0.0},
                    "orientation": {"x": 0.0, "y": 0.0, "z": np.sqrt(0.5), "w": np.sqrt(0.5)},
                },
            }
            writer.write_message("/pose", pose_schema, pose, log_time=t)
        writer.finish()
    with open_log(path) as reader:
        assert reader.odometry_topic == "/pose"
        frames = list(reader)
    assert frames[2].gt_pose is not None
    np.testing.assert_allclose(frames[2].gt_pose[:3, 3], [0.0, 4.0, 0.0])
    np.testing.assert_allclose(frames[2].gt_pose[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)


def test_big_endian_cloud_through_mcap(tmp_path: Path) -> None:
    columns = cloud_columns(50, 7, labels=False)
    message = pointcloud2_message(columns, T0_NS)
    big = {name: values.astype(values.dtype.newbyteorder(">")) for name, values in columns.items()}
    packed = np.empty(50, dtype=np.dtype([(n, v.dtype) for n, v in big.items()]))
    for name, values in big.items():
        packed[name] = values
    message.update(is_bigendian=True, data=packed.tobytes())
    path = write_pointcloud2_log(tmp_path / "be.mcap", [message])
    with open_log(path) as reader:
        (frame,) = list(reader)
    np.testing.assert_array_equal(frame.points[:, 0], columns["x"])
    np.testing.assert_array_equal(frame.intensity, columns["intensity"])


def test_reader_streams_with_bounded_memory(tmp_path: Path) -> None:
    """A 40-frame log of ~16 MB decoded points is read with a small fraction of it in memory at once."""
    n_frames, n_points = 40, 25_000
    clouds = [cloud_columns(n_points, seed % 3) for seed in range(n_frames)]
    path = write_pointcloud2_log(tmp_path / "long.mcap", clouds, chunk_size=400_000)
    del clouds
    one_frame = n_points * (24 + 4 + 8)  # float64 xyz + float32 intensity + int64 labels
    tracemalloc.start()
    try:
        count = 0
        with open_log(path) as reader:
            for frame in reader:
                count += 1
                assert frame.points.shape == (n_points, 3)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert count == n_frames
    assert peak < 8 * one_frame, f"peak {peak / 2**20:.1f} MiB for frames of {one_frame / 2**20:.1f} MiB"


def test_reader_iterates_once(tmp_path: Path) -> None:
    path = write_pointcloud2_log(tmp_path / "once.mcap", [cloud_columns(5, 0)])
    with open_log(path) as reader:
        list(reader)
        with pytest.raises(RuntimeError):
            list(reader)


def test_unchunked_log_is_read(tmp_path: Path) -> None:
    """Messages at the top level (a writer with chunking off), copied byte for byte from a chunked log."""
    clouds = [cloud_columns(40, seed) for seed in range(3)]
    source = write_pointcloud2_log(tmp_path / "chunked.mcap", clouds, poses=straight_poses(3))
    out = tmp_path / "flat.mcap"
    with source.open("rb") as stream, out.open("wb") as sink:
        writer = RawWriter(sink, use_chunking=False)
        writer.start(profile="ros2", library="pwm-tests")
        ids: dict[int, int] = {}
        for schema, channel, message in make_reader(stream).iter_messages():
            if channel.id not in ids:
                assert schema is not None
                schema_id = writer.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, schema_id)
            writer.add_message(ids[channel.id], message.log_time, message.data, message.publish_time)
        writer.finish()
    with open_log(out) as reader:
        frames = list(reader)
        assert reader.status == "ok" and reader.odometry_topic == ODOM_TOPIC
    assert len(frames) == 3
    np.testing.assert_array_equal(frames[2].points[:, 0], clouds[2]["x"])
    assert frames[2].gt_pose is not None and frames[2].gt_pose[0, 3] == pytest.approx(1.6)
