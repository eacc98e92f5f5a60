"""Streaming point-cloud frames out of an MCAP drive log: ``open_log(path) -> LogReader``, iterable of ``Frame``.

Reads ``sensor_msgs/msg/PointCloud2`` (ROS 2, CDR), ``sensor_msgs/PointCloud2`` (ROS 1, ``ros1msg``) and
``foxglove.PointCloud`` (protobuf or JSON). The file is scanned
first (``perception.logscan``: bombs refused, truncation found, topics known), then read linearly one chunk at a
time, so memory is bounded by one chunk plus a few frames whatever the log's length. A truncated log yields what
is readable and reports ``status == "partial"`` with the reason; so does a log with corrupt chunks, which are
skipped. Ground-truth poses come from an odometry topic when the log has one, interpolated to each cloud's time.
Clouds are put into the vehicle frame (``base_link`` by default) through the log's ``/tf`` and ``/tf_static``
(``perception.frames``); a cloud already in that frame, or without a frame id, is used as is, and so is every cloud
of a log that has no tf topic at all (there is nothing to place it with: the vehicle frame is assumed), unless
explicit ``extrinsics`` say where the sensor sits (they then place every cloud, whatever the log's tf says).
Which topics are read is ``perception.topics.choose_topics``' decision; the message walk is
``perception.mcap_messages``; poses and time stamps are read by ``perception.poses``.

Example::

    with open_log("drive.mcap") as reader:
        for frame in reader:
            print(frame.index, frame.points.shape)
        print(reader.status, reader.error)
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, BinaryIO, Literal

import numpy as np
from mcap.records import Channel
from numpy.typing import NDArray

from perception.errors import InvalidLogError, InvalidPointCloudError, TransformNotFoundError
from perception.frames import (
    DEFAULT_VEHICLE_FRAME,
    Extrinsics,
    TfTree,
    Transform,
    apply,
    normalise_frame,
    tf_transforms,
)
from perception.logscan import DEFAULT_MAX_LOG_RATIO, LogLayout, scan_log
from perception.mcap_messages import Decoder, MessageStream
from perception.pointfields import (
    DecodedCloud,
    decode_foxglove_pointcloud,
    decode_pointcloud2,
    drop_bad_points,
)
from perception.poses import PoseTrack, decoded_pose, frame_id, stamp_ns
from perception.topics import TopicChoice, choose_topics

__all__ = [
    "DEFAULT_MAX_CHUNK_BYTES",
    "DEFAULT_MAX_LOG_RATIO",
    "DEFAULT_MAX_RATIO",
    "Frame",
    "LogReader",
    "ReadOptions",
    "open_log",
]

log = logging.getLogger(__name__)

# The memory one inflated chunk may take: the reader holds one chunk at a time, so this bounds a log's
# decompression memory; writers chunk at 1-4 MiB, and one chunk holds at least one (large) cloud message.
DEFAULT_MAX_CHUNK_BYTES = 64 * 2**20
DEFAULT_MAX_RATIO = 1000.0

# A cloud waits at most this many messages for the odometry message after it (logs interleave the two).
_MAX_PENDING_FRAMES = 16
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


@dataclass(frozen=True)
class ReadOptions:
    """How a log is read, beside which topics: the decompression caps, the checks of each cloud and where its
    points are placed (``open_log`` documents each)."""

    max_chunk_bytes: int
    max_ratio: float
    max_log_ratio: float
    max_points: int
    max_abs_coordinate_m: float
    skip_invalid_frames: bool
    vehicle_frame: str
    extrinsics: Extrinsics | None


class LogReader:
    """An open MCAP log positioned on one point-cloud topic. Iterate it once for its frames.

    After iteration, ``status`` is ``"ok"`` or ``"partial"`` and ``error`` says why it is partial.
    """

    def __init__(
        self, path: Path, stream: BinaryIO, layout: LogLayout, choice: TopicChoice, options: ReadOptions
    ) -> None:
        self.path = path
        self.choice = choice
        self.topic = choice.cloud
        self.cloud_format = choice.cloud_format
        self.odometry_topic = choice.pose
        self.topics = layout.topics()
        self._stream = stream
        self._layout = layout
        self._options = options
        # tf topic -> static (a /tf_static holds for the whole log); no tf topic: clouds are in the vehicle frame.
        self._tf_topics = dict(choice.tf)
        self._extrinsics = options.extrinsics.matrix() if options.extrinsics is not None else None
        self.vehicle_frame = normalise_frame(options.vehicle_frame)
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
        # Read lazily, once: the chunk limits travel with the stream rather than being copied here.
        self._messages = MessageStream(
            stream, layout, options.max_chunk_bytes, options.max_ratio, self._problems, path.name
        )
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
        poses = PoseTrack(keep=4 * _MAX_PENDING_FRAMES)
        pending: deque[tuple[int, _CloudMessage]] = deque()
        index = 0
        for topic, log_time, decoded in self._decoded_messages():
            if topic == self.odometry_topic:
                pose = decoded_pose(decoded)
                if pose is not None:
                    poses.add(log_time if (stamp := stamp_ns(decoded)) is None else stamp, pose)
            elif topic in self._tf_topics:
                self._add_tf(decoded, self._tf_topics[topic])
            else:
                pending.append((log_time if decoded.stamp_ns is None else decoded.stamp_ns, decoded))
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
            for parent, child, t, t_ns in tf_transforms(message):
                self._tf.add(parent, child, t, t_ns, static)
        except (AttributeError, TypeError, ValueError) as exc:  # a zero quaternion, NaN, an empty frame id
            log.warning("%s: ignoring a tf message: %s", self.path.name, exc)

    def _to_vehicle(self, frame: str, t_ns: int) -> Transform | None:
        """The transform of a cloud in ``frame`` into the vehicle frame; None when it is there already.
        Raises ``TransformNotFoundError`` / ``TfCycleError``."""
        if self._extrinsics is not None:
            return self._extrinsics  # the user said where the sensor is: that wins over the log's tf
        frame = normalise_frame(frame)
        if not frame or frame == self.vehicle_frame or not self._tf_topics:
            return None
        return self._tf.lookup(self.vehicle_frame, frame, t_ns)

    def _placeable(self, frame: str, t_ns: int) -> bool:
        try:
            self._to_vehicle(frame, t_ns)
        except TransformNotFoundError:
            return False
        return True

    def _frame(self, index: int, timestamp_ns: int, message: _CloudMessage, poses: PoseTrack) -> Frame:
        to_vehicle = self._to_vehicle(message.frame_id, timestamp_ns)
        cloud = message.cloud
        if to_vehicle is not None:
            cloud = replace(cloud, points=apply(to_vehicle, cloud.points))
        decoded, dropped = drop_bad_points(cloud, self._options.max_abs_coordinate_m)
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
        """(topic, log time, decoded message) for the cloud topic (a ``_CloudMessage``), the pose and tf topics."""
        wanted = {self.topic, *self._tf_topics} | ({self.odometry_topic} if self.odometry_topic else set())
        messages = self._messages
        decoders: dict[int, Decoder | None] = {}
        for channel, log_time, payload in messages:
            if channel.topic not in wanted:
                continue
            if channel.id not in decoders:
                decoders[channel.id] = self._decoder_for(channel, messages)
            decoder = decoders[channel.id]
            if decoder is None:
                continue
            item = self._decode(channel.topic, decoder, payload)
            if item is not None:
                yield channel.topic, log_time, item

    def _decode(self, topic: str, decoder: Decoder, payload: memoryview) -> Any | None:
        """The decoded message (a cloud unpacked to numpy); None when it is skipped for a defect."""
        try:
            message = decoder(bytes(payload))
        except Exception as exc:  # decoders raise anything (struct.error, IndexError...) on bad bytes
            error = InvalidPointCloudError(f"message on {topic} cannot be decoded: {exc}")
            if topic != self.topic:  # a bad pose or tf message costs that message, not the log
                log.warning("%s: ignoring a message on %s: %s", self.path.name, topic, error)
                self.bad_pose_messages += 1
                return None
            if not self._options.skip_invalid_frames:
                raise error from exc
            self._skip("undecodable_message", str(error))
            return None
        if topic != self.topic:
            return message
        decode_cloud = decode_pointcloud2 if self.cloud_format == "ros2" else decode_foxglove_pointcloud
        try:
            cloud = decode_cloud(message, self._options.max_points)
        except InvalidPointCloudError as exc:
            if not self._options.skip_invalid_frames:
                raise
            self._skip("invalid_point_cloud", str(exc))
            return None
        cloud.stamp_ns = stamp_ns(message)
        return _CloudMessage(cloud, frame_id(message))

    def _skip(self, reason: str, detail: str) -> None:
        log.warning("%s: skipping a message on %s: %s", self.path.name, self.topic, detail)
        self.frames_skipped[reason] = self.frames_skipped.get(reason, 0) + 1
        self.skip_details[reason] = detail

    def _decoder_for(self, channel: Channel, messages: MessageStream) -> Decoder | None:
        try:
            decoder = messages.decoder(channel)
        except Exception as exc:  # schema parsers raise their own types (InvalidFieldDefinition, NameError...)
            if channel.topic == self.topic:
                raise InvalidLogError(f"schema of topic {channel.topic} cannot be parsed: {exc}") from exc
            # A broken pose schema costs the ground truth, not the clouds.
            log.warning("%s: ignoring pose topic %s: bad schema: %s", self.path.name, channel.topic, exc)
            self._problems.append(f"pose topic {channel.topic} unreadable: {exc}")
            return None
        if decoder is None and channel.topic == self.topic:
            raise InvalidLogError(f"no decoder for topic {channel.topic} ({channel.message_encoding})")
        return decoder


@dataclass
class _CloudMessage:
    """A decoded cloud and the frame its points are in."""

    cloud: DecodedCloud
    frame_id: str

    @property
    def stamp_ns(self) -> int | None:
        return self.cloud.stamp_ns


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
    *,
    poses_required: bool = False,
    extrinsics: Extrinsics | None = None,
) -> LogReader:
    """Open an MCAP log on its point-cloud topic and pose topic (``perception.topics.choose_topics``: the named
    ones, else the only one of each kind; ``poses_required`` when the poses localise, ``--poses log``).

    Raises ``InvalidLogError`` (not an MCAP / corrupt), ``DecompressionBombError`` (a chunk over
    ``max_chunk_bytes`` or ``max_ratio``, or all chunks together over ``max_log_ratio`` times the file size),
    ``NoPointCloudTopicError`` (the message lists the topics found), ``NoPoseTopicError`` (a named pose topic the
    log lacks, or none while ``poses_required``), ``AmbiguousTopicError`` (several candidates, none chosen; lists
    them), and ``FileNotFoundError`` / ``IsADirectoryError`` for a bad path. While iterating:
    ``InvalidPointCloudError`` for an inconsistent cloud message, unless ``skip_invalid_frames`` (then it is counted
    in ``frames_skipped``); points with NaN/inf/absurd coordinates (beyond ``max_abs_coordinate_m``) are dropped
    and counted; ``TransformNotFoundError`` (naming the cloud's frame and ``vehicle_frame``) when the log has tf
    but no chain from a cloud's frame to the vehicle frame (and no ``extrinsics``), ``TfCycleError`` when its tf
    loops.
    """
    options = ReadOptions(
        max_chunk_bytes,
        max_ratio,
        max_log_ratio,
        max_points,
        max_abs_coordinate_m,
        skip_invalid_frames,
        vehicle_frame,
        extrinsics,
    )
    path = Path(path)
    stream = path.open("rb")
    try:
        layout = scan_log(stream, max_chunk_bytes, max_ratio, max_log_ratio)
        choice = choose_topics(layout, topic, odometry_topic, poses_required)
        return LogReader(path, stream, layout, choice, options)
    except BaseException:
        stream.close()
        raise
