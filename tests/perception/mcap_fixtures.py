"""Real MCAP files for perception tests, written with the official writers (``mcap_ros2.writer`` for ROS 2 CDR,
``mcap_protobuf.writer`` for Foxglove protobuf, ``mcap.writer`` for other channels), plus hand-built hostile files
(bombs, truncations) whose damage cannot be produced through a writer.

Other perception tests may import these helpers: ``cloud_columns`` makes a reproducible labelled cloud,
``write_pointcloud2_log`` a ROS 2 log with optional ground-truth odometry.
"""

from __future__ import annotations

import io
import json
import struct
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import zstandard
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from mcap.writer import CompressionType
from mcap.writer import Writer as RawWriter
from mcap_protobuf.writer import Writer as ProtobufWriter
from mcap_ros2.writer import Writer as Ros2Writer
from numpy.typing import NDArray

from perception.rosmsg import (
    ODOMETRY,
    ODOMETRY_MSGDEF,
    POINTCLOUD2,
    POINTCLOUD2_MSGDEF,
    odometry_message,
    pointcloud2_message,
)

MAGIC = b"\x89MCAP0\r\n"
LIDAR_TOPIC = "/lidar/points"
ODOM_TOPIC = "/odom/ground_truth"
T0_NS = 1_700_000_000_000_000_000


def cloud_columns(n: int, seed: int = 0, labels: bool = True) -> dict[str, NDArray[Any]]:
    """x, y, z, intensity (float32) and optionally a SemanticKITTI-style label (uint32, instance id on top)."""
    rng = np.random.default_rng(seed)
    columns: dict[str, NDArray[Any]] = {
        "x": rng.uniform(-40, 40, n).astype(np.float32),
        "y": rng.uniform(-40, 40, n).astype(np.float32),
        "z": rng.uniform(-2, 3, n).astype(np.float32),
        "intensity": rng.uniform(0, 1, n).astype(np.float32),
    }
    if labels:
        semantic = rng.choice(np.array([40, 44, 10, 50, 70], dtype=np.uint32), n)
        instance = rng.integers(0, 2**16, n, dtype=np.uint32)
        columns["label"] = (instance << np.uint32(16)) | semantic
    return columns


def straight_poses(n: int, step_m: float = 0.8) -> list[NDArray[np.float64]]:
    """Sensor poses driving straight along x, ``step_m`` per frame."""
    poses = []
    for i in range(n):
        pose = np.eye(4)
        pose[0, 3] = i * step_m
        poses.append(pose)
    return poses


def write_pointcloud2_log(
    path: Path,
    clouds: Sequence[dict[str, NDArray[Any]] | dict[str, Any]],
    hz: float = 10.0,
    poses: Sequence[NDArray[np.float64]] | None = None,
    topic: str = LIDAR_TOPIC,
    extra_cloud_topics: Sequence[str] = (),
    chunk_size: int = 1 << 20,
    compression: CompressionType = CompressionType.ZSTD,
    extra_pose_topics: Mapping[str, Sequence[NDArray[np.float64]]] | None = None,
) -> Path:
    """A ROS 2 MCAP with one PointCloud2 per cloud (a column dict, or an already built message dict for hostile
    messages) and, when ``poses`` is given, a nav_msgs/Odometry after each cloud at the same time on
    ``ODOM_TOPIC`` (then one on each of ``extra_pose_topics``, a second odometry source, with its own poses)."""
    pose_topics = {ODOM_TOPIC: poses, **(extra_pose_topics or {})} if poses is not None else {}
    with path.open("wb") as stream:
        writer = Ros2Writer(stream, chunk_size=chunk_size, compression=compression)
        cloud_schema = writer.register_msgdef(POINTCLOUD2, POINTCLOUD2_MSGDEF)
        odom_schema = writer.register_msgdef(ODOMETRY, ODOMETRY_MSGDEF) if pose_topics else None
        for i, cloud in enumerate(clouds):
            t = T0_NS + int(i * 1e9 / hz)
            message = cloud if "header" in cloud else pointcloud2_message(dict(cloud), t)
            for name in (topic, *extra_cloud_topics):
                writer.write_message(name, cloud_schema, message, log_time=t, publish_time=t, sequence=i)
            for pose_topic, topic_poses in pose_topics.items():
                odom = odometry_message(topic_poses[i], t)
                writer.write_message(pose_topic, odom_schema, odom, log_time=t, publish_time=t, sequence=i)
        writer.finish()
    return path


def foxglove_cloud(columns: dict[str, NDArray[Any]], timestamp_ns: int) -> PointCloud:
    """A foxglove.PointCloud holding float32 x/y/z/intensity and, when present, a uint32 label (Foxglove codes)."""
    codes = {np.dtype(np.float32): PackedElementField.FLOAT32, np.dtype(np.uint32): PackedElementField.UINT32}
    names = list(columns)
    dtype = np.dtype([(name, np.asarray(columns[name]).dtype.newbyteorder("<")) for name in names])
    packed = np.empty(len(columns["x"]), dtype=dtype)
    for name in names:
        packed[name] = columns[name]
    message = PointCloud(frame_id="lidar", point_stride=dtype.itemsize, data=packed.tobytes())
    message.timestamp.FromNanoseconds(timestamp_ns)
    for name in names:
        message.fields.add(name=name, offset=dtype.fields[name][1], type=codes[np.dtype(columns[name].dtype)])  # type: ignore[index]
    return message


def write_foxglove_log(
    path: Path, clouds: Sequence[dict[str, NDArray[Any]]], hz: float = 10.0, topic: str = "/velodyne"
) -> Path:
    """A protobuf MCAP with one foxglove.PointCloud per cloud."""
    with path.open("wb") as stream:
        writer = ProtobufWriter(stream, chunk_size=1 << 20)
        for i, cloud in enumerate(clouds):
            t = T0_NS + int(i * 1e9 / hz)
            writer.write_message(topic, foxglove_cloud(cloud, t), log_time=t, publish_time=t, sequence=i)
        writer.finish()
    return path


def write_log_without_clouds(path: Path) -> Path:
    """A valid MCAP with a JSON /diagnostics channel and a ROS 2 odometry channel, but no point cloud."""
    with path.open("wb") as stream:
        writer = RawWriter(stream)
        writer.start(profile="", library="pwm-tests")
        schema = writer.register_schema(name="diag", encoding="jsonschema", data=b'{"type": "object"}')
        channel = writer.register_channel(topic="/diagnostics", message_encoding="json", schema_id=schema)
        odom_schema = writer.register_schema(name=ODOMETRY, encoding="ros2msg", data=ODOMETRY_MSGDEF.encode())
        writer.register_channel(topic=ODOM_TOPIC, message_encoding="cdr", schema_id=odom_schema)
        for i in range(5):
            writer.add_message(channel, log_time=T0_NS + i, publish_time=T0_NS + i, data=json.dumps({"i": i}).encode())
        writer.finish()
    return path


def truncate_file(path: Path, keep_fraction: float) -> Path:
    """Cut a file to the first ``keep_fraction`` of its bytes, as an interrupted copy would."""
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep_fraction)])
    return path


# -- hand-built records for hostile files -------------------------------------------------------------------------


def _record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def _string(text: str) -> bytes:
    raw = text.encode()
    return struct.pack("<I", len(raw)) + raw


def _chunk(payload: bytes, declared_uncompressed: int, compression: str) -> bytes:
    body = struct.pack("<QQQI", 0, 0, declared_uncompressed, 0) + _string(compression)
    return _record(0x06, body + struct.pack("<Q", len(payload)) + payload)


def _wrap(chunk: bytes) -> bytes:
    header = _record(0x01, _string("ros2") + _string("pwm-tests"))
    data_end = _record(0x0F, struct.pack("<I", 0))
    footer = _record(0x02, struct.pack("<QQI", 0, 0, 0))
    return MAGIC + header + chunk + data_end + footer + MAGIC


def declared_bomb_bytes(declared: int = 2**40) -> bytes:
    """A ~200-byte MCAP whose one chunk claims to inflate to ``declared`` bytes (1 TiB by default)."""
    return _wrap(_chunk(zstandard.ZstdCompressor().compress(b"\0" * 64), declared, "zstd"))


def ratio_bomb_bytes(inflated: int = 64 * 2**20) -> bytes:
    """A real zstd bomb: a few KB that truly inflate to ``inflated`` bytes of zeros (far beyond 1000:1)."""
    compressor = zstandard.ZstdCompressor(level=19)
    out = io.BytesIO()
    with compressor.stream_writer(out, closefd=False, size=inflated) as writer:
        block = b"\0" * (1 << 20)
        for _ in range(inflated // len(block)):
            writer.write(block)
    return _wrap(_chunk(out.getvalue(), inflated, "zstd"))


def lying_chunk_bytes(real: int = 1 << 20, declared: int = 4096) -> bytes:
    """A chunk that declares ``declared`` bytes (a harmless ratio) but inflates to ``real``: caught while
    inflating, after at most ``declared + 1`` bytes of output."""
    payload = zstandard.ZstdCompressor(write_content_size=False).compress(b"\1" * real)
    return _wrap(_chunk(payload, declared, "zstd"))


def write_padded_log(path: Path, chunks: int = 2, chunk_bytes: int = 40 * 2**20, every: int = 1024) -> Path:
    """A log written by the official writer whose ``chunks`` zstd chunks each inflate ``chunk_bytes`` from a few
    hundred times fewer: one random byte in ``every`` zeros keeps each chunk's ratio under 1000:1 and its size
    under the per-chunk cap, so only the whole-log budget can tell it from a log."""
    rng = np.random.default_rng(7)
    with path.open("wb") as stream:
        writer = RawWriter(stream, chunk_size=chunk_bytes, compression=CompressionType.ZSTD)
        writer.start(profile="", library="pwm-tests")
        channel = writer.register_channel(topic="/pad", message_encoding="application/octet-stream", schema_id=0)
        for i in range(chunks):
            data = np.zeros(chunk_bytes, dtype=np.uint8)
            data[::every] = rng.integers(1, 255, len(data[::every]), dtype=np.uint8)
            writer.add_message(channel, log_time=T0_NS + i, publish_time=T0_NS + i, data=data.tobytes())
            del data
        writer.finish()
    return path
