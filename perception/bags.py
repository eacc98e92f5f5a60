"""Converting a ROS 1 ``.bag`` file or a ROS 2 bag folder (sqlite3 or mcap storage) into a ROS 2 MCAP drive log.

The bag is read with ``rosbags`` (its ``AnyReader`` and its own ROS 1 / CDR deserialisers); each point-cloud,
odometry, pose and tf message is written again with the official ``mcap_ros2`` writer under the ROS 2 Humble
definition of its type, so ``pwm ingest`` keeps one reader (``perception.reader``) for every input. Other topics
are left out (counted in the report). ROS 1 messages carry the same fields as ROS 2 ones plus ``header.seq``,
which the ROS 2 definition does not name and the writer therefore drops. Header stamps are kept, and the bag's
receive times become the MCAP log times. The log is written to a temporary file next to the target and renamed
into place at the end, so a failed conversion leaves nothing behind.

Example::

    report = convert_bag(Path("drive.bag"), Path("drive.mcap"))
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from mcap_ros2.writer import Writer
from pydantic import BaseModel
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from durable.atomic import atomic_output
from perception.convert import check_output
from perception.errors import ConversionError

log = logging.getLogger(__name__)

# Types copied into the MCAP (rosbags names ROS 1 types the ROS 2 way: sensor_msgs/PointCloud2 is
# sensor_msgs/msg/PointCloud2); ROS 1's tf/tfMessage has TFMessage's fields and is written as one.
COPIED_TYPES: dict[str, str] = {
    "sensor_msgs/msg/PointCloud2": "sensor_msgs/msg/PointCloud2",
    "nav_msgs/msg/Odometry": "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/PoseStamped": "geometry_msgs/msg/PoseStamped",
    "tf2_msgs/msg/TFMessage": "tf2_msgs/msg/TFMessage",
    "tf/msg/tfMessage": "tf2_msgs/msg/TFMessage",
}
_POINTCLOUD = "sensor_msgs/msg/PointCloud2"
_ROS2_METADATA = "metadata.yaml"


class InvalidBagError(ConversionError):
    """The bag cannot be read: not a bag, truncated, corrupt, or a message its own definition does not decode."""


class BagConvertReport(BaseModel):
    """What a bag conversion wrote."""

    out: str
    source: str
    kind: str  # "ros1" or "ros2"
    messages: int
    point_clouds: int
    topics: list[str]
    skipped_topics: list[str]
    bytes: int
    seconds: float


def is_bag(path: Path) -> bool:
    """A ROS 1 bag file (``.bag``) or a ROS 2 bag folder (one holding ``metadata.yaml``)."""
    return (path.suffix == ".bag" and not path.is_dir()) or (path / _ROS2_METADATA).is_file()


def convert_bag(
    source: Path,
    out: Path,
    overwrite: bool = False,
    on_progress: Callable[[int, int], None] | None = None,
) -> BagConvertReport:
    """Rewrite the point-cloud, odometry/pose and tf messages of the bag ``source`` into the MCAP log ``out``.

    Raises ``InvalidBagError`` for a bag that cannot be read (corrupt, truncated, undecodable message) or holds no
    ``sensor_msgs/PointCloud2`` topic, and ``ConversionError`` for a source that is no bag or an existing ``out``
    without ``overwrite``.
    """
    started = time.perf_counter()
    if not source.exists():
        raise ConversionError(f"{source} does not exist")
    if not is_bag(source):
        raise ConversionError(f"{source} is neither a ROS 1 .bag file nor a ROS 2 bag folder (with {_ROS2_METADATA})")
    check_output(out, overwrite)
    ros2 = get_typestore(Stores.ROS2_HUMBLE)  # the definitions written, and the types of a bag that embeds none
    with _open_bag(source, ros2) as reader, atomic_output(out) as stream:
        copied = [c for c in reader.connections if c.msgtype in COPIED_TYPES]
        skipped = sorted({c.topic for c in reader.connections if c.msgtype not in COPIED_TYPES})
        if not any(c.msgtype == _POINTCLOUD for c in copied):
            found = ", ".join(sorted(f"{c.topic} ({c.msgtype})" for c in reader.connections)) or "none"
            raise InvalidBagError(f"bag {source} holds no sensor_msgs/PointCloud2 topic; topics: {found}")
        writer = Writer(stream)
        schemas = {
            name: writer.register_msgdef(name, ros2.generate_msgdef(name, ros_version=2)[0])
            for name in {COPIED_TYPES[c.msgtype] for c in copied}
        }
        total = sum(c.msgcount for c in copied)
        written = clouds = 0
        for connection, timestamp, raw in _messages(reader, copied, source):
            message = _plain(_deserialize(reader, raw, connection.msgtype, connection.topic))
            schema = schemas[COPIED_TYPES[connection.msgtype]]
            writer.write_message(
                connection.topic, schema, message, log_time=timestamp, publish_time=timestamp, sequence=written
            )
            written += 1
            clouds += connection.msgtype == _POINTCLOUD
            if on_progress is not None:
                on_progress(written, total)
        writer.finish()
    report = BagConvertReport(
        out=str(out),
        source=str(source),
        kind="ros2" if source.is_dir() else "ros1",
        messages=written,
        point_clouds=clouds,
        topics=sorted({c.topic for c in copied}),
        skipped_topics=skipped,
        bytes=out.stat().st_size,
        seconds=round(time.perf_counter() - started, 3),
    )
    log.info("converted %s (%d messages, %d clouds) into %s", source, written, clouds, out)
    return report


@contextmanager
def _open_bag(source: Path, default_typestore: Any) -> Iterator[AnyReader]:
    try:
        reader = AnyReader([source], default_typestore=default_typestore)
        reader.open()
    except Exception as exc:  # rosbags raises its own errors, and struct/yaml/sqlite ones on damaged files
        raise InvalidBagError(f"bag {source} cannot be read: {_reason(exc)}") from exc
    try:
        yield reader
    finally:
        reader.close()


def _messages(reader: AnyReader, connections: list[Any], source: Path) -> Iterator[tuple[Any, int, bytes]]:
    try:
        yield from reader.messages(connections=connections)
    except Exception as exc:  # a truncated or corrupt chunk/record surfaces while iterating
        raise InvalidBagError(f"bag {source} is damaged: {_reason(exc)}") from exc


def _deserialize(reader: AnyReader, raw: bytes, msgtype: str, topic: str) -> Any:
    try:
        return reader.deserialize(raw, msgtype)
    except Exception as exc:  # AnyReaderError on bad bytes; others (IndexError...) from damaged lengths
        raise InvalidBagError(f"message on {topic} ({msgtype}) cannot be decoded: {_reason(exc)}") from exc


def _plain(value: Any) -> Any:
    """A rosbags message as the dicts, lists and bytes ``mcap_ros2``'s writer takes (it refuses numpy arrays)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value) if f.name != "__msgtype__"}
    if isinstance(value, np.ndarray):
        return value.tobytes() if value.dtype == np.uint8 else value.tolist()
    if isinstance(value, list):
        return [_plain(v) for v in value]
    return value


def _reason(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__
