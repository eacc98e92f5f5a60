"""Streaming point-cloud frames out of an MCAP drive log: ``open_log(path) -> LogReader``, iterable of ``Frame``.

Reads ``sensor_msgs/msg/PointCloud2`` (ROS 2, CDR), ``sensor_msgs/PointCloud2`` (ROS 1, ``ros1msg``) and
``foxglove.PointCloud`` (protobuf or JSON). The file is scanned
first (``perception.logscan``: bombs refused, truncation found, topics known), then read linearly one chunk at a
time, so memory is bounded by one chunk plus a few frames whatever the log's length. A truncated log yields what
is readable and reports ``status == "partial"`` with the reason; so does a log with corrupt chunks, which are
skipped. Ground-truth poses come from an odometry topic when the log has one, interpolated to each cloud's time.
Clouds are put into the vehicle frame (``base_link`` by default) through the log's ``/tf`` and ``/tf_static``
(``perception.frames``); a cloud already in that frame, or without a frame id, is used as is, and so is every cloud
of a log that has no tf topic at all (there is nothing to place it with: the vehicle frame is assumed).

Example::

    with open_log("drive.mcap") as reader:
        for frame in reader:
            print(frame.index, frame.points.shape)
        print(reader.status, reader.error)
"""

from __future__ import annotations

import logging
import struct
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, BinaryIO, Literal

import numpy as np
from mcap.opcode import Opcode
from mcap.records import Channel, Schema
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_ros1.decoder import DecoderFactory as Ros1DecoderFactory
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory
from numpy.typing import NDArray

from perception.decompress import CorruptChunkError
from perception.errors import (
    AmbiguousTopicError,
    InvalidLogError,
    InvalidPointCloudError,
    NoPointCloudTopicError,
    TransformNotFoundError,
)
from perception.foxglove_json import FoxgloveJsonDecoderFactory
from perception.frames import (
    DEFAULT_VEHICLE_FRAME,
    STATIC_TOPIC_SUFFIX,
    TF_SCHEMAS,
    TfTree,
    Transform,
    apply,
    normalise_frame,
    tf_transforms,
)
from perception.logscan import (
    DEFAULT_MAX_LOG_RATIO,
    MAGIC,
    RECORD_PREFIX,
    LogLayout,
    check_chunk,
    iter_chunk_records,
    iter_records,
    parse_meta_record,
    read_chunk_header,
    read_chunk_payload,
    scan_log,
)
from perception.pointfields import (
    DecodedCloud,
    decode_foxglove_pointcloud,
    decode_pointcloud2,
    drop_bad_points,
)
from perception.rosmsg import quaternion_to_rotation, rotation_to_quaternion

log = logging.getLogger(__name__)

# The memory one inflated chunk may take: the reader holds one chunk at a time, so this bounds a log's
# decompression memory; writers chunk at 1-4 MiB, and one chunk holds at least one (large) cloud message.
DEFAULT_MAX_CHUNK_BYTES = 64 * 2**20
DEFAULT_MAX_RATIO = 1000.0

# (schema name, message encoding) pairs read as point clouds and as poses. A ROS 1 PointCloud2 has the ROS 2
# message's fields, so it is unpacked the same way ("ros2").
POINTCLOUD_SCHEMAS: dict[tuple[str, str], Literal["ros2", "foxglove"]] = {
    ("sensor_msgs/msg/PointCloud2", "cdr"): "ros2",
    ("sensor_msgs/PointCloud2", "cdr"): "ros2",
    ("sensor_msgs/PointCloud2", "ros1"): "ros2",
    ("foxglove.PointCloud", "protobuf"): "foxglove",
    ("foxglove.PointCloud", "json"): "foxglove",  # turned into the protobuf message by perception.foxglove_json
}
POSE_SCHEMAS = {
    ("nav_msgs/msg/Odometry", "cdr"),
    ("nav_msgs/Odometry", "cdr"),
    ("geometry_msgs/msg/PoseStamped", "cdr"),
    ("geometry_msgs/PoseStamped", "cdr"),
    ("nav_msgs/Odometry", "ros1"),
    ("geometry_msgs/PoseStamped", "ros1"),
    ("foxglove.PoseInFrame", "protobuf"),
}
_MESSAGE_FIXED = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time

# A cloud waits at most this many messages for the odometry message after it (logs interleave the two).
_MAX_PENDING_FRAMES = 16
# Poses further than this from a cloud's time are not used for it.
_MAX_POSE_GAP_NS = 250_000_000
# No lidar sees further than this; a coordinate beyond it is a corrupt value (1e30, a float read as int...).
DEFAULT_MAX_ABS_COORDINATE_M = 10_000.0


@dataclass
class Frame:
    """One lidar sweep. ``points`` in the vehicle frame (metres; the sensor frame moved by the log's tf, see
    ``open_log``); ``gt_pose`` the pose (4x4) from the log's odometry topic when present; ``point_times`` per-point
    time offsets when the cloud carries them; ``dropped_points`` how many points of the message were dropped for
    NaN, inf or absurd coordinates."""

    index: int
    timestamp_ns: int
    points: NDArray[np.float64]
    intensity: NDArray[np.float32] | None
    labels: NDArray[np.int64] | None
    gt_pose: NDArray[np.float64] | None
    point_times: NDArray[np.float64] | None = None
    dropped_points: int = 0


class LogReader:
    """An open MCAP log positioned on one point-cloud topic. Iterate it once for its frames.

    After iteration, ``status`` is ``"ok"`` or ``"partial"`` and ``error`` says why it is partial.
    """

    def __init__(
        self,
        path: Path,
        stream: BinaryIO,
        layout: LogLayout,
        topic: str,
        cloud_format: Literal["ros2", "foxglove"],
        odometry_topic: str | None,
        max_chunk_bytes: int,
        max_ratio: float,
        max_points: int,
        max_abs_coordinate_m: float = DEFAULT_MAX_ABS_COORDINATE_M,
        skip_invalid_frames: bool = False,
        tf_topics: dict[str, bool] | None = None,
        vehicle_frame: str = DEFAULT_VEHICLE_FRAME,
    ) -> None:
        self.path = path
        self.topic = topic
        self.cloud_format = cloud_format
        self.odometry_topic = odometry_topic
        self.topics = layout.topics()
        self._stream = stream
        self._layout = layout
        self._max_chunk_bytes = max_chunk_bytes
        self._max_ratio = max_ratio
        self._max_points = max_points
        self._max_abs_coordinate_m = max_abs_coordinate_m
        self._skip_invalid_frames = skip_invalid_frames
        # tf topic -> static (a /tf_static holds for the whole log); no tf topic: clouds are in the vehicle frame.
        self._tf_topics = dict(tf_topics or {})
        self.vehicle_frame = normalise_frame(vehicle_frame)
        self._tf = TfTree()
        self.frames_read = 0
        self.dropped_points = 0
        # Cloud messages refused (only with skip_invalid_frames): reason -> count; the last message of each.
        self.frames_skipped: dict[str, int] = {}
        self.skip_details: dict[str, str] = {}
        self.bad_pose_messages = 0
        self._problems: list[str] = []
        if layout.truncated and layout.truncation:
            self._problems.append(layout.truncation)
        self._problems.extend(layout.corrupt_chunks)
        self._iterated = False

    # -- what the caller sees ---------------------------------------------------------------------------------
    @property
    def expected_frames(self) -> int | None:
        """Point-cloud messages on the topic according to the summary, if the log has a complete one."""
        counts = self._layout.message_counts
        if counts is None:
            return None
        ids = [c.id for c in self._layout.channels.values() if c.topic == self.topic]
        return sum(counts.get(i, 0) for i in ids)

    @property
    def truncated(self) -> bool:
        """The file ends before its footer: frames come up to the damage, then iteration stops cleanly."""
        return self._layout.truncated

    @property
    def status(self) -> Literal["ok", "partial"]:
        return "partial" if self._problems else "ok"

    @property
    def error(self) -> str | None:
        return "; ".join(dict.fromkeys(self._problems)) if self._problems else None

    def __enter__(self) -> LogReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._stream.close()

    def __iter__(self) -> Iterator[Frame]:
        if self._iterated:
            raise RuntimeError("a LogReader can be iterated once")
        self._iterated = True
        poses = _PoseTrack()
        pending: deque[tuple[int, _CloudMessage]] = deque()
        index = 0
        for topic, log_time, decoded in self._decoded_messages():
            if topic == self.odometry_topic:
                pose = decoded_pose(decoded)
                if pose is not None:
                    poses.add(log_time if (stamp := _stamp_ns(decoded)) is None else stamp, pose)
            elif topic in self._tf_topics:
                self._add_tf(decoded, self._tf_topics[topic])
            else:
                pending.append((log_time if (stamp := _stamp_ns(decoded)) is None else stamp, decoded))
            # A cloud is released once a pose at or after its time arrived and its sensor's transform is known (a
            # /tf_static recorded just after the first clouds), or once it waited long enough.
            while pending and (
                len(pending) > _MAX_PENDING_FRAMES
                or (
                    (self.odometry_topic is None or poses.latest_ns >= pending[0][0])
                    and self._placeable(pending[0][1].frame_id, pending[0][0])
                )
            ):
                yield self._frame(index, *pending.popleft(), poses)
                index += 1
        while pending:
            yield self._frame(index, *pending.popleft(), poses)
            index += 1

    # -- internals ----------------------------------------------------------------------------------------------
    def _add_tf(self, message: Any, static: bool) -> None:
        try:
            for parent, child, t, stamp_ns in tf_transforms(message):
                self._tf.add(parent, child, t, stamp_ns, static)
        except (AttributeError, TypeError, ValueError) as exc:  # a zero quaternion, NaN, an empty frame id
            log.warning("%s: ignoring a tf message: %s", self.path.name, exc)

    def _to_vehicle(self, frame_id: str, t_ns: int) -> Transform | None:
        """The transform of a cloud in ``frame_id`` into the vehicle frame; None when it is there already.
        Raises ``TransformNotFoundError`` / ``TfCycleError``."""
        frame = normalise_frame(frame_id)
        if not frame or frame == self.vehicle_frame or not self._tf_topics:
            return None
        return self._tf.lookup(self.vehicle_frame, frame, t_ns)

    def _placeable(self, frame_id: str, t_ns: int) -> bool:
        try:
            self._to_vehicle(frame_id, t_ns)
        except TransformNotFoundError:
            return False
        return True

    def _frame(self, index: int, timestamp_ns: int, message: _CloudMessage, poses: _PoseTrack) -> Frame:
        to_vehicle = self._to_vehicle(message.frame_id, timestamp_ns)
        cloud = message.cloud
        if to_vehicle is not None:
            cloud = replace(cloud, points=apply(to_vehicle, cloud.points))
        decoded, dropped = drop_bad_points(cloud, self._max_abs_coordinate_m)
        if dropped:
            log.debug("%s: frame %d: dropped %d non-finite or absurd points", self.path.name, index, dropped)
        self.frames_read += 1
        self.dropped_points += dropped
        return Frame(
            index=index,
            timestamp_ns=int(timestamp_ns),
            points=decoded.points,
            intensity=decoded.intensity,
            labels=decoded.labels,
            gt_pose=poses.at(timestamp_ns) if self.odometry_topic else None,
            point_times=decoded.times,
            dropped_points=dropped,
        )

    def _decoded_messages(self) -> Iterator[tuple[str, int, Any]]:
        """(topic, log time, decoded message) for the cloud topic (already unpacked to numpy) and the pose topic."""
        wanted = {self.topic, *self._tf_topics} | ({self.odometry_topic} if self.odometry_topic else set())
        schemas: dict[int, Schema] = dict(self._layout.schemas)
        channels: dict[int, Channel] = dict(self._layout.channels)
        decoders: dict[int, Callable[[Any], Any] | None] = {}
        factories = (
            Ros2DecoderFactory(),
            Ros1DecoderFactory(),
            ProtobufDecoderFactory(),
            FoxgloveJsonDecoderFactory(),
        )

        def decode(channel_id: int, payload: memoryview, log_time: int) -> tuple[str, int, Any] | None:
            channel = channels.get(channel_id)
            if channel is None or channel.topic not in wanted:
                return None
            if channel_id not in decoders:
                decoders[channel_id] = self._decoder_for(channel, schemas, factories)
            decoder = decoders[channel_id]
            if decoder is None:
                return None
            try:
                message = decoder(bytes(payload))
            except Exception as exc:  # decoders raise anything (struct.error, IndexError...) on bad bytes
                error = InvalidPointCloudError(f"message on {channel.topic} cannot be decoded: {exc}")
                if channel.topic != self.topic:  # a bad pose or tf message costs that message, not the log
                    log.warning("%s: ignoring a message on %s: %s", self.path.name, channel.topic, error)
                    self.bad_pose_messages += 1
                    return None
                if not self._skip_invalid_frames:
                    raise error from exc
                self._skip("undecodable_message", str(error))
                return None
            if channel.topic != self.topic:
                return channel.topic, log_time, message
            decode_cloud = decode_pointcloud2 if self.cloud_format == "ros2" else decode_foxglove_pointcloud
            try:
                cloud = decode_cloud(message, self._max_points)
            except InvalidPointCloudError as exc:
                if not self._skip_invalid_frames:
                    raise
                self._skip("invalid_point_cloud", str(exc))
                return None
            return channel.topic, log_time, _CloudMessage(_with_stamp(cloud, message), _frame_id(message))

        stream = self._stream
        for opcode, offset, length in iter_records(stream, len(MAGIC), self._layout.readable_end):
            if opcode == Opcode.CHUNK:
                try:
                    chunk = read_chunk_header(stream, offset, length)
                    # Checked again here, not only in the scan: the file may have changed under us.
                    check_chunk(chunk, self._max_chunk_bytes, self._max_ratio)
                    data = read_chunk_payload(stream, chunk)
                    records = list(iter_chunk_records(data, offset))
                except CorruptChunkError as exc:
                    log.warning("%s: skipping %s", self.path.name, exc)
                    self._problems.append(str(exc))
                    continue
                view = memoryview(data)
                for inner_opcode, start, end in records:
                    if inner_opcode == Opcode.MESSAGE:
                        item = _message(view, start, end, decode)
                        if item is not None:
                            yield item
                    elif inner_opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                        try:
                            _register(parse_meta_record(inner_opcode, bytes(view[start:end])), schemas, channels)
                        except InvalidLogError as exc:  # the summary (or an earlier copy) may still know it
                            self._problems.append(f"chunk at byte {offset}: {exc}")
            elif opcode == Opcode.MESSAGE:
                stream.seek(offset + RECORD_PREFIX)
                view = memoryview(stream.read(length))
                item = _message(view, 0, length, decode)
                if item is not None:
                    yield item
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                stream.seek(offset + RECORD_PREFIX)
                _register(parse_meta_record(opcode, stream.read(length)), schemas, channels)
            elif opcode == Opcode.DATA_END:
                return

    def _skip(self, reason: str, detail: str) -> None:
        log.warning("%s: skipping a message on %s: %s", self.path.name, self.topic, detail)
        self.frames_skipped[reason] = self.frames_skipped.get(reason, 0) + 1
        self.skip_details[reason] = detail

    def _decoder_for(
        self, channel: Channel, schemas: dict[int, Schema], factories: tuple[Any, ...]
    ) -> Callable[[Any], Any] | None:
        schema = schemas.get(channel.schema_id)
        for factory in factories:
            try:
                decoder = factory.decoder_for(channel.message_encoding, schema)
            except Exception as exc:  # schema parsers raise their own types (InvalidFieldDefinition, NameError...)
                if channel.topic == self.topic:
                    raise InvalidLogError(f"schema of topic {channel.topic} cannot be parsed: {exc}") from exc
                # A broken pose schema costs the ground truth, not the clouds.
                log.warning("%s: ignoring pose topic %s: bad schema: %s", self.path.name, channel.topic, exc)
                self._problems.append(f"pose topic {channel.topic} unreadable: {exc}")
                return None
            if decoder is not None:
                return decoder
        if channel.topic == self.topic:
            raise InvalidLogError(f"no decoder for topic {channel.topic} ({channel.message_encoding})")
        return None


def open_log(
    path: str | Path,
    topic: str | None = None,
    max_chunk_bytes: int = DEFAULT_MAX_CHUNK_BYTES,
    max_ratio: float = DEFAULT_MAX_RATIO,
    odometry_topic: str | None = None,
    max_points: int = 10_000_000,
    max_abs_coordinate_m: float = DEFAULT_MAX_ABS_COORDINATE_M,
    skip_invalid_frames: bool = False,
    max_log_ratio: float = DEFAULT_MAX_LOG_RATIO,
    vehicle_frame: str = DEFAULT_VEHICLE_FRAME,
) -> LogReader:
    """Open an MCAP log on its point-cloud topic (picked automatically when there is exactly one).

    Raises ``InvalidLogError`` (not an MCAP / corrupt), ``DecompressionBombError`` (a chunk over
    ``max_chunk_bytes`` or ``max_ratio``, or all chunks together over ``max_log_ratio`` times the file size),
    ``NoPointCloudTopicError`` (the message lists the topics found), ``AmbiguousTopicError`` (several candidates,
    none chosen; lists them), and ``FileNotFoundError`` / ``IsADirectoryError`` for a bad path. While iterating:
    ``InvalidPointCloudError`` for an inconsistent cloud message, unless ``skip_invalid_frames`` (then it is counted
    in ``frames_skipped``); points with NaN/inf/absurd coordinates (beyond ``max_abs_coordinate_m``) are dropped
    and counted; ``TransformNotFoundError`` (naming the cloud's frame and ``vehicle_frame``) when the log has tf
    but no chain from a cloud's frame to the vehicle frame, ``TfCycleError`` when its tf loops.
    """
    path = Path(path)
    stream = path.open("rb")
    try:
        layout = scan_log(stream, max_chunk_bytes, max_ratio, max_log_ratio)
        cloud_topics = _topics_of_kind(layout, set(POINTCLOUD_SCHEMAS))
        chosen = _choose_topic(layout, cloud_topics, topic)
        cloud_format = POINTCLOUD_SCHEMAS[cloud_topics[chosen]]
        pose_topic = odometry_topic
        if pose_topic is None:
            candidates = sorted(_topics_of_kind(layout, POSE_SCHEMAS))
            pose_topic = candidates[0] if candidates else None
            if len(candidates) > 1:
                log.info("%s: several pose topics %s; using %s", path.name, candidates, pose_topic)
        elif pose_topic not in _topics_of_kind(layout, POSE_SCHEMAS):
            raise InvalidLogError(f"odometry topic {pose_topic!r} is not a pose topic of this log")
        tf_topics = {t: t.endswith(STATIC_TOPIC_SUFFIX) for t in _topics_of_kind(layout, TF_SCHEMAS)}
        return LogReader(
            path,
            stream,
            layout,
            chosen,
            cloud_format,
            pose_topic,
            max_chunk_bytes,
            max_ratio,
            max_points,
            max_abs_coordinate_m,
            skip_invalid_frames,
            tf_topics,
            vehicle_frame,
        )
    except BaseException:
        stream.close()
        raise


def _topics_of_kind(layout: LogLayout, kinds: set[tuple[str, str]]) -> dict[str, tuple[str, str]]:
    out: dict[str, tuple[str, str]] = {}
    for channel in layout.channels.values():
        schema = layout.schemas.get(channel.schema_id)
        key = (schema.name if schema else "", channel.message_encoding)
        if key in kinds:
            out[channel.topic] = key
    return out


def _choose_topic(layout: LogLayout, cloud_topics: dict[str, tuple[str, str]], topic: str | None) -> str:
    found = layout.topics()
    listing = ", ".join(f"{t} ({s or 'no schema'})" for t, s in sorted(found.items())) or "none"
    if topic is not None:
        if topic not in cloud_topics:
            raise NoPointCloudTopicError(f"topic {topic!r} is not a point-cloud topic of this log; topics: {listing}")
        return topic
    if not cloud_topics:
        extra = f" ({layout.truncation})" if layout.truncated else ""
        # A cloud schema in an encoding no decoder reads is the likely mistake: name it and what is read.
        cloud_names = {name for name, _ in POINTCLOUD_SCHEMAS}
        unread = sorted(
            f"{channel.topic} ({schema.name} in message encoding {channel.message_encoding!r})"
            for channel in layout.channels.values()
            if (schema := layout.schemas.get(channel.schema_id)) is not None and schema.name in cloud_names
        )
        if unread:
            readable = ", ".join(sorted({f"{name} as {enc}" for name, enc in POINTCLOUD_SCHEMAS}))
            raise NoPointCloudTopicError(
                f"log holds no point-cloud topic pwm can decode{extra}: {'; '.join(unread)}; pwm reads {readable}"
            )
        raise NoPointCloudTopicError(f"log holds no point-cloud topic{extra}; topics found: {listing}")
    if len(cloud_topics) > 1:
        raise AmbiguousTopicError(
            f"log has several point-cloud topics, choose one with --topic: {', '.join(sorted(cloud_topics))}"
        )
    return next(iter(cloud_topics))


def _register(record: Any, schemas: dict[int, Schema], channels: dict[int, Channel]) -> None:
    if isinstance(record, Schema):
        schemas[record.id] = record
    elif isinstance(record, Channel):
        channels[record.id] = record


def _message(
    view: memoryview, start: int, end: int, decode: Callable[[int, memoryview, int], tuple[str, int, Any] | None]
) -> tuple[str, int, Any] | None:
    if end - start < _MESSAGE_FIXED.size:
        raise InvalidLogError("message record shorter than its fixed fields")
    channel_id, _sequence, log_time, _publish = _MESSAGE_FIXED.unpack_from(view, start)
    return decode(channel_id, view[start + _MESSAGE_FIXED.size : end], log_time)


# -- time stamps and poses ----------------------------------------------------------------------------------------


@dataclass
class _CloudMessage:
    """A decoded cloud and the frame its points are in."""

    cloud: DecodedCloud
    frame_id: str

    @property
    def stamp_ns(self) -> int | None:
        return self.cloud.stamp_ns


def _frame_id(message: Any) -> str:
    """``header.frame_id`` of a ROS message, ``frame_id`` of a Foxglove one; "" when it has none."""
    header = getattr(message, "header", None)
    frame = getattr(header, "frame_id", None) if header is not None else getattr(message, "frame_id", None)
    return frame if isinstance(frame, str) else ""


def _with_stamp(cloud: DecodedCloud, message: Any) -> DecodedCloud:
    cloud.stamp_ns = _stamp_ns(message)
    return cloud


def _stamp_ns(message: Any) -> int | None:
    """Header time of a ROS message or a Foxglove timestamp, None when unset (then the log time is used)."""
    if isinstance(message, DecodedCloud | _CloudMessage):
        return message.stamp_ns
    try:
        if hasattr(message, "header") and hasattr(message.header.stamp, "secs"):  # ROS 1 (genpy) time
            ns = int(message.header.stamp.secs) * 1_000_000_000 + int(message.header.stamp.nsecs)
        elif hasattr(message, "header"):
            ns = int(message.header.stamp.sec) * 1_000_000_000 + int(message.header.stamp.nanosec)
        elif hasattr(message, "timestamp"):
            ns = int(message.timestamp.seconds) * 1_000_000_000 + int(message.timestamp.nanos)
        else:
            return None
    except (AttributeError, TypeError, ValueError):
        return None
    return ns if ns > 0 else None


def decoded_pose(message: Any) -> NDArray[np.float64] | None:
    """4x4 pose from a decoded nav_msgs/Odometry or foxglove.PoseInFrame; None when unusable (NaN, zero quat)."""
    try:
        pose = message.pose.pose if hasattr(message.pose, "pose") else message.pose
        p, q = pose.position, pose.orientation
        rotation = quaternion_to_rotation(float(q.x), float(q.y), float(q.z), float(q.w))
        translation = np.array([float(p.x), float(p.y), float(p.z)])
    except (AttributeError, TypeError, ValueError):
        return None
    if not np.all(np.isfinite(translation)):
        return None
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = translation
    return out


class _PoseTrack:
    """Recent poses by time; interpolated (linear translation, normalised-lerp rotation) at a cloud's time."""

    def __init__(self) -> None:
        self._times: deque[int] = deque()
        self._poses: deque[NDArray[np.float64]] = deque()
        self.latest_ns = -1

    def add(self, t_ns: int, pose: NDArray[np.float64]) -> None:
        if self._times and t_ns <= self._times[-1]:
            return  # out of order or duplicate: the interpolation needs increasing times
        self._times.append(t_ns)
        self._poses.append(pose)
        self.latest_ns = t_ns
        while len(self._times) > 4 * _MAX_PENDING_FRAMES:
            self._times.popleft()
            self._poses.popleft()

    def at(self, t_ns: int) -> NDArray[np.float64] | None:
        if not self._times:
            return None
        times = np.fromiter(self._times, dtype=np.int64, count=len(self._times))
        i = int(np.searchsorted(times, t_ns))
        if i < len(times) and times[i] == t_ns:
            return self._poses[i].copy()
        if i == 0 or i == len(times):
            nearest = 0 if i == 0 else len(times) - 1
            return self._poses[nearest].copy() if abs(int(times[nearest]) - t_ns) <= _MAX_POSE_GAP_NS else None
        t0, t1 = int(times[i - 1]), int(times[i])
        if min(t_ns - t0, t1 - t_ns) > _MAX_POSE_GAP_NS:
            return None
        w = (t_ns - t0) / (t1 - t0)
        a, b = self._poses[i - 1], self._poses[i]
        qa, qb = np.array(rotation_to_quaternion(a[:3, :3])), np.array(rotation_to_quaternion(b[:3, :3]))
        if float(qa @ qb) < 0:
            qb = -qb
        q = (1 - w) * qa + w * qb
        out = np.eye(4)
        out[:3, :3] = quaternion_to_rotation(*q)
        out[:3, 3] = (1 - w) * a[:3, 3] + w * b[:3, 3]
        return out
