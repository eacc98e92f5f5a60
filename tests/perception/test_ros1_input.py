"""ROS 1 MCAP input (``ros1msg`` ``sensor_msgs/PointCloud2`` and ``nav_msgs/Odometry``): the same simulated drive
recorded through ``mcap-ros1-support``'s writer gives the same frames and the same samples as its ROS 2 recording.

The simulator writes ROS 2 (``mcap_ros2``'s writer); the ROS 1 copy is made message by message from the decoded
ROS 2 messages, as ``genpy`` messages (the classes ``mcap_ros1`` itself generates from the ``ros1msg`` text)
serialised by ``mcap_ros1.writer.Writer``: no bytes of our own making.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros1.writer import Writer as Ros1Writer
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

from perception.grid import GridSpec
from perception.ingest import IngestConfig, ingest_log
from perception.reader import open_log

try:  # a ROS 1 installation's genpy when there is one, else the copy mcap_ros1 vendors (as its decoder does)
    from genpy import Time, dynamic
except ImportError:
    from mcap_ros1._vendor.genpy import dynamic
    from mcap_ros1._vendor.genpy.rostime import Time

_SEP = "=" * 80 + "\n"
_HEADER = ("std_msgs/Header", "uint32 seq\ntime stamp\nstring frame_id\n")
POINTCLOUD2_ROS1 = (
    "Header header\nuint32 height\nuint32 width\nPointField[] fields\nbool is_bigendian\nuint32 point_step\n"
    "uint32 row_step\nuint8[] data\nbool is_dense\n"
    + "".join(
        f"{_SEP}MSG: {name}\n{text}"
        for name, text in (
            _HEADER,
            (
                "sensor_msgs/PointField",
                "uint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\nuint8 INT32=5\nuint8 UINT32=6\n"
                "uint8 FLOAT32=7\nuint8 FLOAT64=8\nstring name\nuint32 offset\nuint8 datatype\nuint32 count\n",
            ),
        )
    )
)
ODOMETRY_ROS1 = (
    "Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
    "geometry_msgs/TwistWithCovariance twist\n"
    + "".join(
        f"{_SEP}MSG: {name}\n{text}"
        for name, text in (
            _HEADER,
            ("geometry_msgs/PoseWithCovariance", "Pose pose\nfloat64[36] covariance\n"),
            ("geometry_msgs/Pose", "Point position\nQuaternion orientation\n"),
            ("geometry_msgs/Point", "float64 x\nfloat64 y\nfloat64 z\n"),
            ("geometry_msgs/Quaternion", "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"),
            ("geometry_msgs/TwistWithCovariance", "Twist twist\nfloat64[36] covariance\n"),
            ("geometry_msgs/Twist", "Vector3 linear\nVector3 angular\n"),
            ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n"),
        )
    )
)
LOG_TIME_SHIFT_NS = 3_000_000
# Message classes generated from the definitions, as mcap_ros1's decoder generates them.
CLOUD_TYPES = dynamic.generate_dynamic("sensor_msgs/PointCloud2", POINTCLOUD2_ROS1)
ODOMETRY_TYPES = dynamic.generate_dynamic("nav_msgs/Odometry", ODOMETRY_ROS1)
# The PointCloud2 fields ROS 1 and ROS 2 spell and type alike, copied as they are.
CLOUD_SCALARS = ("height", "width", "is_bigendian", "point_step", "row_step", "is_dense")


def _header(types: dict[str, Any], header: Any, seq: int) -> Any:
    stamp = Time(int(header.stamp.sec), int(header.stamp.nanosec))
    return types["std_msgs/Header"](seq=seq, stamp=stamp, frame_id=header.frame_id)


def _cloud(msg: Any, seq: int) -> Any:
    types = CLOUD_TYPES
    fields = [types["sensor_msgs/PointField"](f.name, f.offset, f.datatype, f.count) for f in msg.fields]
    same = {name: getattr(msg, name) for name in CLOUD_SCALARS}
    return types["sensor_msgs/PointCloud2"](
        header=_header(types, msg.header, seq), fields=fields, data=bytes(msg.data), **same
    )


def _odometry(msg: Any, seq: int) -> Any:
    t = ODOMETRY_TYPES
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
    pose = t["geometry_msgs/Pose"](
        t["geometry_msgs/Point"](p.x, p.y, p.z), t["geometry_msgs/Quaternion"](q.x, q.y, q.z, q.w)
    )
    twist = t["geometry_msgs/Twist"](
        t["geometry_msgs/Vector3"](lin.x, lin.y, lin.z), t["geometry_msgs/Vector3"](ang.x, ang.y, ang.z)
    )
    return t["nav_msgs/Odometry"](
        header=_header(t, msg.header, seq),
        child_frame_id=msg.child_frame_id,
        pose=t["geometry_msgs/PoseWithCovariance"](pose, list(msg.pose.covariance)),
        twist=t["geometry_msgs/TwistWithCovariance"](twist, list(msg.twist.covariance)),
    )


def _as_ros1(ros2_log: Path, out: Path) -> Path:
    """Every message of a ROS 2 log rewritten as ROS 1 through mcap_ros1's writer, same topics and header stamps.

    The log times are moved by ``LOG_TIME_SHIFT_NS``: the frames' times must come from the ROS 1 header stamps."""
    with ros2_log.open("rb") as src, out.open("wb") as dst:
        writer = Ros1Writer(dst)
        reader = make_reader(src, decoder_factories=[Ros2DecoderFactory()])
        for seq, (schema, channel, message, decoded) in enumerate(reader.iter_decoded_messages()):
            assert schema is not None
            if schema.name == "sensor_msgs/msg/PointCloud2":
                ros1 = _cloud(decoded, seq)
            elif schema.name == "nav_msgs/msg/Odometry":
                ros1 = _odometry(decoded, seq)
            else:
                raise AssertionError(f"unexpected schema {schema.name}")
            shifted = message.log_time + LOG_TIME_SHIFT_NS
            writer.write_message(channel.topic, ros1, log_time=shifted, publish_time=shifted)
        writer.finish()
    return out


@pytest.fixture(scope="module")
def drives(tmp_path_factory: pytest.TempPathFactory, grid_drive: Path) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("ros1")
    return grid_drive, _as_ros1(grid_drive, root / "drive-ros1.mcap")


def test_a_ros1_log_is_ros1_on_the_wire(drives: tuple[Path, Path]) -> None:
    _, ros1 = drives
    with ros1.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    encodings = {
        (summary.schemas[c.schema_id].name, summary.schemas[c.schema_id].encoding, c.message_encoding)
        for c in summary.channels.values()
    }
    assert encodings == {("sensor_msgs/PointCloud2", "ros1msg", "ros1"), ("nav_msgs/Odometry", "ros1msg", "ros1")}


def test_ros1_frames_and_samples_equal_the_ros2_recordings(drives: tuple[Path, Path]) -> None:
    ros2, ros1 = drives
    with open_log(ros2) as a, open_log(ros1) as b:
        frames_a, frames_b = list(a), list(b)
        assert (a.status, b.status) == ("ok", "ok")
    assert len(frames_a) == len(frames_b) >= 30
    for fa, fb in zip(frames_a, frames_b, strict=True):
        assert fa.timestamp_ns == fb.timestamp_ns
        assert np.array_equal(fa.points, fb.points)
        assert fa.gt_pose is not None and fb.gt_pose is not None
        assert np.array_equal(fa.gt_pose, fb.gt_pose)

    config = IngestConfig(grid=GridSpec(64, 40.0), past_m=10.0, future_m=10.0, stride_m=4.0, odometry="log")
    with ingest_log(ros2, config) as run_a, ingest_log(ros1, config) as run_b:
        samples_a, samples_b = list(run_a), list(run_b)
    assert len(samples_a) == len(samples_b) >= 1
    for sa, sb in zip(samples_a, samples_b, strict=True):
        assert sa.meta.pose_xy_yaw == sb.meta.pose_xy_yaw and sa.meta.timestamp_ns == sb.meta.timestamp_ns
        assert np.array_equal(sa.x_past, sb.x_past) and np.array_equal(sa.x_full, sb.x_full)
    assert run_b.report.labels == "labels"
