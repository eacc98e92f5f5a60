"""Which topics of a scanned MCAP log hold the clouds, the poses and the tf, and why those were picked.

``choose_topics(layout, topic, pose_topic, poses_required)`` is the one decision both the reader (``open_log``) and
``pwm inspect`` (``perception.inspect``) use, so what inspect says ingestion would pick is what it picks. A named
topic that the log lacks, and a choice that is left open (two cloud topics; two pose topics where the poses are
needed), are refused with a typed error that names the candidates and the flag that settles it.

Example::

    choice = choose_topics(scan_log(stream, ...), topic=None, pose_topic=None)
    print(choice.cloud, choice.cloud_reason)   # "/lidar/points", "the only point-cloud topic"
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from perception.errors import AmbiguousTopicError, NoPointCloudTopicError, NoPoseTopicError
from perception.frames import STATIC_TOPIC_SUFFIX, TF_SCHEMAS
from perception.logscan import LogLayout

CloudFormat = Literal["ros2", "foxglove"]

# (schema name, message encoding) pairs read as point clouds and as poses. A ROS 1 PointCloud2 has the ROS 2
# message's fields, so it is unpacked the same way ("ros2").
POINTCLOUD_SCHEMAS: dict[tuple[str, str], CloudFormat] = {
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


@dataclass(frozen=True)
class TopicChoice:
    """The topics a log is read from. ``pose`` is None when the log has no pose topic or several and the poses
    are not needed (KISS-ICP localises; the poses would only be a ground truth to compare with). ``tf`` maps each
    tf topic to whether it is static (``/tf_static`` holds for the whole log)."""

    cloud: str
    cloud_format: CloudFormat
    cloud_reason: str
    pose: str | None
    pose_reason: str
    cloud_candidates: tuple[str, ...] = ()
    pose_candidates: tuple[str, ...] = ()
    tf: dict[str, bool] = field(default_factory=dict)


def topics_of_kind(layout: LogLayout, kinds: set[tuple[str, str]]) -> dict[str, tuple[str, str]]:
    """Topic -> (schema name, message encoding) of every channel whose pair is one of ``kinds``."""
    out: dict[str, tuple[str, str]] = {}
    for channel in layout.channels.values():
        schema = layout.schemas.get(channel.schema_id)
        key = (schema.name if schema else "", channel.message_encoding)
        if key in kinds:
            out[channel.topic] = key
    return out


def tf_topics(layout: LogLayout) -> dict[str, bool]:
    """The log's tf topics, each with whether it is static."""
    return {t: t.endswith(STATIC_TOPIC_SUFFIX) for t in topics_of_kind(layout, TF_SCHEMAS)}


def choose_topics(
    layout: LogLayout, topic: str | None = None, pose_topic: str | None = None, poses_required: bool = False
) -> TopicChoice:
    """The cloud and pose topics to read: the named ones (checked), else the only candidate of each kind.

    Raises ``NoPointCloudTopicError`` (no readable cloud topic, or ``topic`` is not one; lists the topics found),
    ``AmbiguousTopicError`` (several cloud topics and none named; several pose topics and none named while
    ``poses_required``; lists them) and ``NoPoseTopicError`` (``pose_topic`` is not a pose topic of the log, or
    none exists while ``poses_required``).
    """
    clouds = topics_of_kind(layout, set(POINTCLOUD_SCHEMAS))
    cloud, cloud_reason = choose_cloud(layout, topic)
    poses = sorted(topics_of_kind(layout, POSE_SCHEMAS))
    pose, pose_reason = choose_pose(layout, pose_topic, poses_required)
    return TopicChoice(
        cloud=cloud,
        cloud_format=POINTCLOUD_SCHEMAS[clouds[cloud]],
        cloud_reason=cloud_reason,
        pose=pose,
        pose_reason=pose_reason,
        cloud_candidates=tuple(sorted(clouds)),
        pose_candidates=tuple(poses),
        tf=tf_topics(layout),
    )


def _listing(layout: LogLayout) -> str:
    return ", ".join(f"{t} ({s or 'no schema'})" for t, s in sorted(layout.topics().items())) or "none"


def choose_cloud(layout: LogLayout, topic: str | None) -> tuple[str, str]:
    """The cloud topic and why (``choose_topics``' first half; raises as it does)."""
    clouds = topics_of_kind(layout, set(POINTCLOUD_SCHEMAS))
    if topic is not None:
        if topic not in clouds:
            raise NoPointCloudTopicError(
                f"topic {topic!r} is not a point-cloud topic of this log; topics: {_listing(layout)}"
            )
        return topic, "named with --topic"
    if not clouds:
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
        raise NoPointCloudTopicError(f"log holds no point-cloud topic{extra}; topics found: {_listing(layout)}")
    if len(clouds) > 1:
        raise AmbiguousTopicError(
            f"log has several point-cloud topics, choose one with --topic: {', '.join(sorted(clouds))}"
        )
    return next(iter(clouds)), "the only point-cloud topic"


def choose_pose(layout: LogLayout, pose_topic: str | None, required: bool = False) -> tuple[str | None, str]:
    """The pose topic (None: none used) and why (``choose_topics``' second half; raises as it does)."""
    poses = sorted(topics_of_kind(layout, POSE_SCHEMAS))
    if pose_topic is not None:
        if pose_topic not in poses:
            found = ", ".join(poses) or "none"
            raise NoPoseTopicError(
                f"topic {pose_topic!r} is not a pose topic of this log (nav_msgs/Odometry, "
                f"geometry_msgs/PoseStamped or foxglove.PoseInFrame); pose topics: {found}; topics: {_listing(layout)}"
            )
        return pose_topic, "named with --pose-topic"
    if not poses:
        if required:
            raise NoPoseTopicError(
                f"--poses log needs a pose topic, and this log has none; topics: {_listing(layout)}; localise with "
                "--poses kiss-icp instead"
            )
        return None, "no pose topic in the log; KISS-ICP localises the clouds"
    if len(poses) == 1:
        return poses[0], "the only pose topic"
    if required:
        raise AmbiguousTopicError(f"log has several pose topics, choose one with --pose-topic: {', '.join(poses)}")
    # Only a ground truth for KISS-ICP to be compared with: not worth refusing the log, but not guessed either.
    return None, f"ambiguous: {len(poses)} pose topics, pass --pose-topic to compare KISS-ICP with one"
