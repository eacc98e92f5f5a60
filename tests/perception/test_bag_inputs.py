"""Bag inputs and JSON Foxglove clouds: the same simulated drive recorded as a ROS 1 ``.bag``, a ROS 2 bag folder
(sqlite3 and mcap storage) and an MCAP of JSON ``foxglove.PointCloud`` gives the frames, poses and samples of its
ROS 2 MCAP recording.

The simulator writes ROS 2 MCAP (``mcap_ros2``'s writer). The bags are made message by message from the decoded
messages as ``rosbags`` message classes, serialised by ``rosbags`` (ROS 1 or CDR) and written by
``rosbags.rosbag1.Writer`` / ``rosbags.rosbag2.Writer``; the JSON log is written by ``mcap``'s writer under the
Foxglove JSON schema, the packed ``data`` in base64 as Foxglove's JSON encoding has it: no bytes of our own making.
Bags are converted with ``pwm convert`` (``perception.bags``) and then read by the one MCAP reader.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer as McapWriter
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory
from rosbags.rosbag1 import Writer as Bag1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Bag2Writer
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from cli import main
from perception.bags import InvalidBagError, convert_bag
from perception.errors import InvalidPointCloudError
from perception.grid import GridSpec
from perception.ingest import IngestConfig, ingest_log
from perception.reader import Frame, open_log

ROS1 = get_typestore(Stores.ROS1_NOETIC)
ROS2 = get_typestore(Stores.ROS2_HUMBLE)
CLOUD, ODOM, TF = "sensor_msgs/msg/PointCloud2", "nav_msgs/msg/Odometry", "tf2_msgs/msg/TFMessage"
MOUNT_Z = 1.5
# Foxglove's JSON schema of foxglove.PointCloud (foxglove/schemas, jsonschema/PointCloud.json), the fields used.
_VECTOR = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
FOXGLOVE_POINTCLOUD_JSONSCHEMA = {
    "title": "foxglove.PointCloud",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "frame_id": {"type": "string"},
        "pose": {"type": "object", "properties": {"position": _VECTOR, "orientation": _QUAT}},
        "point_stride": {"type": "integer", "minimum": 0},
        "fields": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {"name": {"type": "string"}, "offset": {"type": "integer"}, "type": {"type": "integer"}},
            },
        },
        "data": {"type": "string", "contentEncoding": "base64"},
    },
    "required": ["timestamp", "frame_id", "pose", "point_stride", "fields", "data"],
}
# sensor_msgs/PointField datatype -> foxglove.NumericType (the two enumerations order the integers differently).
ROS_TO_FOXGLOVE_TYPE = {1: 2, 2: 1, 3: 4, 4: 3, 5: 6, 6: 5, 7: 7, 8: 8}


# -- recordings ---------------------------------------------------------------------------------------------------


def _decoded(log: Path) -> list[tuple[str, str, int, Any]]:
    """(schema name, topic, log time, decoded message) of every message of a ROS 2 MCAP log."""
    with log.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[Ros2DecoderFactory()])
        return [(s.name, c.topic, m.log_time, d) for s, c, m, d in reader.iter_decoded_messages() if s is not None]


def _as_rosbags(ts: Typestore, msgtype: str, msg: Any) -> Any:
    """A decoded mcap_ros2 message as the typestore's message class, field by field (ROS 1 headers get seq 0)."""
    values: dict[str, Any] = {}
    for name, (kind, detail) in ts.fielddefs[msgtype][1]:
        if name == "seq" and not hasattr(msg, "seq"):
            values["seq"] = 0
        else:
            values[name] = _field_value(ts, kind, detail, getattr(msg, name))
    return ts.types[msgtype](**values)


def _field_value(ts: Typestore, kind: int, detail: Any, value: Any) -> Any:
    # rosbags field kinds: 1 base, 2 name (message), 3 array, 4 sequence.
    if kind == 2:
        return _as_rosbags(ts, detail, value)
    if kind in (3, 4):
        (inner_kind, inner), *_ = detail
        if inner_kind == 2:
            return [_as_rosbags(ts, inner, v) for v in value]
        base = inner[0] if isinstance(inner, tuple) else inner
        return np.array(bytearray(value) if base == "uint8" else value, dtype=np.dtype(_NUMPY[base]))
    return value


_NUMPY = {"uint8": np.uint8, "float64": np.float64, "float32": np.float32, "int8": np.int8, "bool": np.bool_}


def _write_ros1_bag(drive: Path, out: Path) -> Path:
    with Bag1Writer(out) as writer:
        connections: dict[str, Any] = {}
        for name, topic, log_time, msg in _decoded(drive):
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, name, typestore=ROS1)
            writer.write(connections[topic], log_time, ROS1.serialize_ros1(_as_rosbags(ROS1, name, msg), name))
    return out


def _write_ros2_bag(drive: Path, out: Path, storage: StoragePlugin, mount_z: float | None = None) -> Path:
    """With ``mount_z``, a /tf_static first says the lidar sits ``mount_z`` m above base_link."""
    messages = _decoded(drive)
    with Bag2Writer(out, version=9, storage_plugin=storage) as writer:
        connections: dict[str, Any] = {}
        if mount_z is not None:
            static = writer.add_connection("/tf_static", TF, typestore=ROS2)
            cloud = next(msg for name, _, _, msg in messages if name == CLOUD)
            writer.write(static, messages[0][2], ROS2.serialize_cdr(_mount(mount_z, cloud.header), TF))
        for name, topic, log_time, msg in messages:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, name, typestore=ROS2)
            writer.write(connections[topic], log_time, ROS2.serialize_cdr(_as_rosbags(ROS2, name, msg), name))
    return out


def _mount(z: float, header: Any) -> Any:
    t = ROS2.types
    stamped = t["geometry_msgs/msg/TransformStamped"](
        header=t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=header.stamp.sec, nanosec=header.stamp.nanosec),
            frame_id="base_link",
        ),
        child_frame_id=header.frame_id,
        transform=t["geometry_msgs/msg/Transform"](
            translation=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=z),
            rotation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        ),
    )
    return t[TF](transforms=[stamped])


def _json_cloud(msg: Any) -> dict[str, Any]:
    assert msg.height == 1 and msg.row_step == msg.point_step * msg.width and not msg.is_bigendian
    return {
        "timestamp": {"sec": msg.header.stamp.sec, "nsec": msg.header.stamp.nanosec},
        "frame_id": msg.header.frame_id,
        "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
        "point_stride": msg.point_step,
        "fields": [{"name": f.name, "offset": f.offset, "type": ROS_TO_FOXGLOVE_TYPE[f.datatype]} for f in msg.fields],
        "data": base64.b64encode(bytes(msg.data)).decode("ascii"),
    }


def _write_json_mcap(drive: Path, out: Path) -> Path:
    """Clouds as JSON foxglove.PointCloud; odometry passed through as the simulator's own CDR records."""
    with drive.open("rb") as src, out.open("wb") as dst:
        writer = McapWriter(dst)
        writer.start(profile="", library="pwm-tests")
        cloud_schema = writer.register_schema(
            name="foxglove.PointCloud", encoding="jsonschema", data=json.dumps(FOXGLOVE_POINTCLOUD_JSONSCHEMA).encode()
        )
        channels: dict[str, int] = {}
        reader = make_reader(src, decoder_factories=[Ros2DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert schema is not None
            if channel.topic not in channels:
                if schema.name == CLOUD:
                    channels[channel.topic] = writer.register_channel(channel.topic, "json", cloud_schema)
                else:
                    copied = writer.register_schema(schema.name, schema.encoding, schema.data)
                    channels[channel.topic] = writer.register_channel(channel.topic, channel.message_encoding, copied)
            data = json.dumps(_json_cloud(decoded)).encode() if schema.name == CLOUD else message.data
            writer.add_message(channels[channel.topic], message.log_time, data, message.publish_time, message.sequence)
        writer.finish()
    return out


@pytest.fixture(scope="module")
def drives(tmp_path_factory: pytest.TempPathFactory, grid_drive: Path) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("bags")
    drive = grid_drive
    return {
        "mcap": drive,
        "ros1-bag": _write_ros1_bag(drive, root / "drive.bag"),
        "ros2-sqlite3": _write_ros2_bag(drive, root / "drive-sqlite3", StoragePlugin.SQLITE3),
        "ros2-mcap": _write_ros2_bag(drive, root / "drive-mcapbag", StoragePlugin.MCAP),
        "json": _write_json_mcap(drive, root / "drive-json.mcap"),
        "ros2-tf": _write_ros2_bag(drive, root / "drive-tf", StoragePlugin.SQLITE3, mount_z=MOUNT_Z),
    }


def _frames(log: Path) -> list[Frame]:
    with open_log(log) as reader:
        frames = list(reader)
        assert reader.status == "ok"
    return frames


@pytest.fixture(scope="module")
def reference(drives: dict[str, Path]) -> list[Frame]:
    return _frames(drives["mcap"])


def _assert_same_frames(frames: list[Frame], reference: list[Frame]) -> None:
    assert len(frames) == len(reference) >= 30
    for a, b in zip(frames, reference, strict=True):
        assert a.timestamp_ns == b.timestamp_ns
        assert np.array_equal(a.points, b.points)
        assert a.intensity is not None and b.intensity is not None and np.array_equal(a.intensity, b.intensity)
        assert a.labels is not None and b.labels is not None and np.array_equal(a.labels, b.labels)
        assert a.gt_pose is not None and b.gt_pose is not None
        assert np.allclose(a.gt_pose, b.gt_pose, rtol=0, atol=1e-12)


def _assert_same_samples(log: Path, reference: Path) -> None:
    config = IngestConfig(grid=GridSpec(64, 40.0), past_m=10.0, future_m=10.0, stride_m=4.0, odometry="log")
    with ingest_log(reference, config) as run_a, ingest_log(log, config) as run_b:
        samples_a, samples_b = list(run_a), list(run_b)
    assert (run_a.report.status, run_b.report.status) == ("ok", "ok")
    assert len(samples_a) == len(samples_b) >= 1
    for sa, sb in zip(samples_a, samples_b, strict=True):
        assert sa.meta.timestamp_ns == sb.meta.timestamp_ns
        assert np.allclose(sa.meta.pose_xy_yaw, sb.meta.pose_xy_yaw, rtol=0, atol=1e-9)
        assert np.array_equal(sa.x_past, sb.x_past) and np.array_equal(sa.x_full, sb.x_full)


# -- bags ---------------------------------------------------------------------------------------------------------


def test_the_recordings_are_what_they_claim(drives: dict[str, Path]) -> None:
    assert drives["ros1-bag"].read_bytes().startswith(b"#ROSBAG V2.0\n")
    assert (drives["ros2-sqlite3"] / "drive-sqlite3.db3").is_file()
    assert (drives["ros2-mcap"] / "drive-mcapbag.mcap").is_file()
    with drives["json"].open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    kinds = {(summary.schemas[c.schema_id].name, c.message_encoding) for c in summary.channels.values()}
    assert kinds == {("foxglove.PointCloud", "json"), (ODOM, "cdr")}


@pytest.mark.parametrize("kind", ["ros1-bag", "ros2-sqlite3", "ros2-mcap"])
def test_a_converted_bag_gives_the_frames_and_samples_of_the_mcap_recording(
    kind: str, drives: dict[str, Path], reference: list[Frame], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / f"{kind}.mcap"
    assert main(["--data-dir", str(tmp_path / "var"), "convert", str(drives[kind]), "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    with out.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    kinds = {(summary.schemas[c.schema_id].name, c.message_encoding) for c in summary.channels.values()}
    assert kinds == {(CLOUD, "cdr"), (ODOM, "cdr")}
    _assert_same_frames(_frames(out), reference)
    if kind == "ros1-bag":  # the samples follow from the frames; one bag kind shows it end to end
        _assert_same_samples(out, drives["mcap"])


def test_a_bags_tf_comes_through_and_places_the_clouds(
    drives: dict[str, Path], reference: list[Frame], tmp_path: Path
) -> None:
    report = convert_bag(drives["ros2-tf"], tmp_path / "tf.mcap")
    assert report.topics == ["/lidar/points", "/odom/ground_truth", "/tf_static"] and report.kind == "ros2"
    frames = _frames(tmp_path / "tf.mcap")
    assert len(frames) == len(reference)
    for a, b in zip(frames, reference, strict=True):
        assert a.timestamp_ns == b.timestamp_ns
        assert np.allclose(a.points, b.points + [0.0, 0.0, MOUNT_Z], rtol=0, atol=1e-9)


def test_json_foxglove_clouds_give_the_frames_and_samples_of_the_cdr_recording(
    drives: dict[str, Path], reference: list[Frame]
) -> None:
    _assert_same_frames(_frames(drives["json"]), reference)
    _assert_same_samples(drives["json"], drives["mcap"])


# -- bad bags -----------------------------------------------------------------------------------------------------


def _truncated_ros1(drives: dict[str, Path], tmp_path: Path) -> Path:
    bad = tmp_path / "truncated.bag"
    data = drives["ros1-bag"].read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    return bad


def _corrupt_ros2(drives: dict[str, Path], tmp_path: Path) -> Path:
    bad = tmp_path / "corrupt"
    bad.mkdir()
    (bad / "metadata.yaml").write_bytes((drives["ros2-sqlite3"] / "metadata.yaml").read_bytes())
    data = (drives["ros2-sqlite3"] / "drive-sqlite3.db3").read_bytes()
    (bad / "drive-sqlite3.db3").write_bytes(data[:100] + bytes(len(data) - 100))
    return bad


def _garbage_bag(drives: dict[str, Path], tmp_path: Path) -> Path:
    bad = tmp_path / "garbage.bag"
    bad.write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)) * 8)
    return bad


@pytest.mark.parametrize("make_bad", [_truncated_ros1, _corrupt_ros2, _garbage_bag])
def test_a_damaged_bag_is_one_line_and_exit_2_with_nothing_written(
    make_bad: Callable[[dict[str, Path], Path], Path],
    drives: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    bad = make_bad(drives, tmp_path)
    out = tmp_path / "out" / "bad.mcap"
    with pytest.raises(InvalidBagError):
        convert_bag(bad, out)
    assert main(["--data-dir", str(tmp_path / "var"), "convert", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "bag" in err
    assert not out.exists() and list(out.parent.iterdir()) == []


def test_a_folder_that_is_no_bag_needs_a_format(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "scans").mkdir()
    code = main(["--data-dir", str(tmp_path / "var"), "convert", str(tmp_path / "scans"), "--out", str(tmp_path / "o")])
    assert code == 2 and "--format" in capsys.readouterr().err


def test_a_json_cloud_that_is_not_base64_is_an_invalid_cloud(tmp_path: Path) -> None:
    log = tmp_path / "bad-json.mcap"
    with log.open("wb") as stream:
        writer = McapWriter(stream)
        writer.start(profile="", library="pwm-tests")
        schema = writer.register_schema(
            name="foxglove.PointCloud", encoding="jsonschema", data=json.dumps(FOXGLOVE_POINTCLOUD_JSONSCHEMA).encode()
        )
        channel = writer.register_channel("/lidar/points", "json", schema)
        body = {"timestamp": {"sec": 1, "nsec": 0}, "frame_id": "", "point_stride": 12, "fields": [], "data": "%%%"}
        writer.add_message(channel, 1, json.dumps(body).encode(), 1)
        writer.finish()
    with open_log(log) as reader, pytest.raises(InvalidPointCloudError, match="base64|JSON"):
        list(reader)
