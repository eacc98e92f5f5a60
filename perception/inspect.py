"""What a drive log holds, before it is ingested: ``inspect_log(path, config) -> LogInspection``.

One pass over the log's messages (``perception.mcap_messages``; chunks are inflated but clouds are not unpacked):
per topic its schema, message count and rate; for point-cloud topics the frame id and point fields of the first
cloud (and whether it carries per-point labels); for pose topics the frame and the path they trace; the tf edges.
Then the topics ingestion would read (``perception.topics.choose_topics``, the same decision) and why, how the
clouds would be put into the vehicle frame, and whether the drive is long enough for ``config``'s windows. Without
a pose topic the path is measured with KISS-ICP, as ingestion measures it, stopping once it is long enough.

Example::

    report = inspect_log(Path("drive.mcap"), IngestConfig())
    print(report.chosen_cloud, report.cloud_reason, report.length.message)
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
from mcap.records import Channel
from pydantic import BaseModel, Field

from perception.errors import AmbiguousTopicError, InvalidLogError, NoPointCloudTopicError, NoPoseTopicError
from perception.frames import TF_SCHEMAS, normalise_frame, tf_transforms
from perception.ingest import IngestConfig, open_configured_log
from perception.ingest_report import longer_drive_advice
from perception.logscan import LogLayout, scan_log
from perception.mcap_messages import Decoder, MessageStream
from perception.odometry import OdometryFailure, make_odometry
from perception.pointfields import LABEL_NAMES
from perception.poses import decoded_pose, frame_id
from perception.topics import POINTCLOUD_SCHEMAS, POSE_SCHEMAS, choose_cloud, choose_pose

log = logging.getLogger(__name__)

# Without poses the path is measured with KISS-ICP over at most this many frames (a minute at 10 Hz is plenty to
# see whether a drive covers a sample's windows; ingestion measures the rest).
MAX_ODOMETRY_FRAMES = 1200
# tf messages decoded per tf topic for its edges (a /tf at 100 Hz over an hour would be 360k decodes).
_MAX_TF_MESSAGES = 1000


class TopicInfo(BaseModel):
    """One topic: schema, encoding, messages and rate (Hz, from the log times; None below two messages)."""

    topic: str
    schema_name: str
    encoding: str
    kind: Literal["cloud", "pose", "tf", "other"]
    messages: int = 0
    rate_hz: float | None = None
    frame_id: str | None = None  # of the first message, for clouds and poses
    point_fields: list[str] = Field(default_factory=list)  # clouds: the first cloud's fields
    points: int | None = None  # clouds: points in the first cloud
    labels: bool = False  # clouds: a per-point label field (SemanticKITTI ids) is present
    path_length_m: float | None = None  # poses: the path the poses trace in the ground plane


class LengthCheck(BaseModel):
    """Whether the drive covers one sample's windows. ``path_m`` is the measured path (a lower bound when
    ``stopped_early``); ``source`` says how it was measured; ``enough`` is None when it could not be."""

    needed_m: float
    past_m: float
    future_m: float
    path_m: float | None
    source: Literal["poses", "kiss-icp", "none"]
    stopped_early: bool = False
    enough: bool | None
    message: str


class LogInspection(BaseModel):
    """What ``inspect_log`` found; ``status`` is ``partial`` (``error`` says why) for a truncated or damaged log."""

    log: str
    size_bytes: int
    status: Literal["ok", "partial"]
    error: str | None = None
    duration_s: float | None
    topics: list[TopicInfo]
    clouds: list[str]
    poses: list[str]
    tf_topics: list[str]
    tf_edges: list[str]  # "parent -> child", as the log's tf publishes them
    labelled: bool  # the chosen cloud topic carries per-point labels
    chosen_cloud: str | None
    cloud_reason: str
    chosen_pose: str | None
    pose_reason: str
    odometry: str  # what ingestion would localise the clouds with, and how to choose the other source
    placement: str  # how the clouds reach the vehicle frame
    length: LengthCheck


def inspect_log(
    path: str | Path, config: IngestConfig, measure_path: bool = True, max_odometry_frames: int = MAX_ODOMETRY_FRAMES
) -> LogInspection:
    """Inspect the MCAP log at ``path`` with the topics, extrinsics, vehicle frame, caps and windows of
    ``config``. A choice left open (several cloud topics, or pose topics where ``--poses log`` needs one) is
    reported, not raised; a topic ``config`` names that the log lacks raises ``NoPointCloudTopicError`` /
    ``NoPoseTopicError``, and a file that is no MCAP log the reader's ``InvalidLogError``."""
    path = Path(path)
    with path.open("rb") as stream:
        layout = scan_log(stream, config.max_chunk_bytes, config.max_ratio, config.max_log_ratio)
        problems = list(dict.fromkeys([*([layout.truncation] if layout.truncation else []), *layout.corrupt_chunks]))
        messages = MessageStream(stream, layout, config.max_chunk_bytes, config.max_ratio, problems, path.name)
        survey = _Survey(messages)
        survey.read()
    cloud, cloud_reason, pose, pose_reason = _choice(layout, config)
    topics = survey.topics()
    by_name = {t.topic: t for t in topics}
    chosen_pose = by_name.get(pose) if pose else None
    length = _length(
        path, config, cloud, chosen_pose.path_length_m if chosen_pose else None, pose, measure_path, max_odometry_frames
    )
    return LogInspection(
        log=path.name,
        size_bytes=layout.size,
        status="partial" if problems else "ok",
        error="; ".join(problems) or None,
        duration_s=survey.duration_s(),
        topics=topics,
        clouds=[t.topic for t in topics if t.kind == "cloud"],
        poses=[t.topic for t in topics if t.kind == "pose"],
        tf_topics=[t.topic for t in topics if t.kind == "tf"],
        tf_edges=sorted(f"{parent} -> {child}" for parent, child in survey.tf_edges),
        labelled=bool(cloud and by_name[cloud].labels),
        chosen_cloud=cloud,
        cloud_reason=cloud_reason,
        chosen_pose=pose,
        pose_reason=pose_reason,
        odometry=_odometry(config, pose),
        placement=_placement(config, by_name.get(cloud) if cloud else None, survey.tf_edges),
        length=length,
    )


def _odometry(config: IngestConfig, pose: str | None) -> str:
    """Which motion estimate ingestion uses: a pose topic is read only with ``--poses log`` (KISS-ICP is the
    default, so a user who named one with ``--pose-topic`` alone is told it is not used)."""
    if config.odometry == "log":
        return f"the log's poses on {pose}" if pose else "the log's poses (choose a pose topic with --pose-topic)"
    if pose:
        return f"KISS-ICP on the clouds (--poses log reads {pose} instead)"
    return "KISS-ICP on the clouds"


def _kind(schema_name: str, encoding: str) -> Literal["cloud", "pose", "tf", "other"]:
    key = (schema_name, encoding)
    if key in POINTCLOUD_SCHEMAS:
        return "cloud"
    if key in POSE_SCHEMAS:
        return "pose"
    return "tf" if key in TF_SCHEMAS else "other"


class _Survey:
    """Counts and first/last times of every channel; the first cloud, every pose and every tf message decoded."""

    def __init__(self, messages: MessageStream) -> None:
        self._messages = messages
        self._count: dict[int, int] = {}
        self._first: dict[int, int] = {}
        self._last: dict[int, int] = {}
        self._info: dict[int, dict[str, Any]] = {}
        self._decoders: dict[int, Decoder | None] = {}
        self._last_xy: dict[int, np.ndarray] = {}
        self.tf_edges: set[tuple[str, str]] = set()

    def read(self) -> None:
        for channel, log_time, payload in self._messages:
            cid = channel.id
            self._count[cid] = self._count.get(cid, 0) + 1
            self._first.setdefault(cid, log_time)
            self._last[cid] = log_time
            kind = _kind(self._schema_name(channel), channel.message_encoding)
            info = self._info.setdefault(cid, {})
            if kind == "other" or (kind == "cloud" and "frame_id" in info):
                continue  # a cloud is unpacked once, for its fields: counting the rest costs no decoding
            if kind == "tf" and self._count[cid] > _MAX_TF_MESSAGES:
                continue  # the edges are known by then: a mount is published from the start
            message = self._decode(channel, payload)
            if message is not None:
                self._note(kind, cid, info, message)

    def _schema_name(self, channel: Channel) -> str:
        schema = self._messages.schemas.get(channel.schema_id)
        return schema.name if schema is not None else ""

    def _decode(self, channel: Channel, payload: memoryview) -> Any | None:
        if channel.id not in self._decoders:
            try:
                self._decoders[channel.id] = self._messages.decoder(channel)
            except Exception as exc:  # a schema its parser refuses: the topic is listed, not read
                log.warning("inspect: topic %s: bad schema: %s", channel.topic, exc)
                self._decoders[channel.id] = None
        decoder = self._decoders[channel.id]
        if decoder is None:
            return None
        try:
            return decoder(bytes(payload))
        except Exception:  # decoders raise anything on bad bytes; inspection only counts that message
            return None

    def _note(self, kind: str, cid: int, info: dict[str, Any], message: Any) -> None:
        if kind == "cloud":
            fields = [str(f.name) for f in getattr(message, "fields", [])]
            step = int(getattr(message, "point_step", 0) or getattr(message, "point_stride", 0) or 0)
            data = getattr(message, "data", b"")
            info.update(frame_id=frame_id(message), point_fields=fields, points=len(data) // step if step else None)
            info["labels"] = any(name in LABEL_NAMES for name in fields)
        elif kind == "pose":
            info.setdefault("frame_id", frame_id(message))
            pose = decoded_pose(message)
            if pose is not None:
                xy = pose[:2, 3]
                if cid in self._last_xy:
                    info["path_length_m"] = info.get("path_length_m", 0.0) + float(np.hypot(*(xy - self._last_xy[cid])))
                else:
                    info.setdefault("path_length_m", 0.0)
                self._last_xy[cid] = xy
        elif kind == "tf":
            try:
                for parent, child, _t, _ns in tf_transforms(message):
                    self.tf_edges.add((normalise_frame(parent), normalise_frame(child)))
            except (AttributeError, TypeError, ValueError):
                pass  # an unusable transform: the reader ignores it too

    def topics(self) -> list[TopicInfo]:
        out = []
        for cid, channel in sorted(self._messages.channels.items(), key=lambda item: item[1].topic):
            n = self._count.get(cid, 0)
            span_s = (self._last.get(cid, 0) - self._first.get(cid, 0)) / 1e9
            schema_name = self._schema_name(channel)
            out.append(
                TopicInfo(
                    topic=channel.topic,
                    schema_name=schema_name,
                    encoding=channel.message_encoding,
                    kind=_kind(schema_name, channel.message_encoding),
                    messages=n,
                    rate_hz=round((n - 1) / span_s, 2) if n > 1 and span_s > 0 else None,
                    **self._info.get(cid, {}),
                )
            )
        return out

    def duration_s(self) -> float | None:
        if not self._first:
            return None
        return (max(self._last.values()) - min(self._first.values())) / 1e9


def _choice(layout: LogLayout, config: IngestConfig) -> tuple[str | None, str, str | None, str]:
    """The topics ingestion would read and why. A choice left open is reported as the reason; a named topic that
    the log lacks raises, as it does at ingestion."""
    cloud, cloud_reason = _reported_choice(
        lambda: choose_cloud(layout, config.topic), config.topic, "--topic", NoPointCloudTopicError
    )
    pose, pose_reason = _reported_choice(
        lambda: choose_pose(layout, config.pose_topic, required=config.odometry == "log"),
        config.pose_topic,
        "--pose-topic",
        NoPoseTopicError,
    )
    return cloud, cloud_reason, pose, pose_reason


def _reported_choice(
    choose: Callable[[], tuple[str | None, str]], named: str | None, flag: str, missing: type[InvalidLogError]
) -> tuple[str | None, str]:
    """One topic choice for the report: an open choice (several candidates, or none) becomes the reason; a topic
    the operator named (``named``) that the log lacks still raises."""
    try:
        return choose()
    except AmbiguousTopicError as exc:
        return None, f"ambiguous: pass {flag} ({exc})"
    except missing as exc:
        if named is not None:
            raise
        return None, str(exc)


def _placement(config: IngestConfig, cloud: TopicInfo | None, edges: set[tuple[str, str]]) -> str:
    """How the chosen clouds reach the vehicle frame, as the reader will do it."""
    if config.extrinsics is not None:
        return f"--extrinsics {config.extrinsics} (x,y,z m, roll,pitch,yaw deg) place every cloud, not the log's tf"
    frame = normalise_frame(cloud.frame_id or "") if cloud is not None else ""
    vehicle = normalise_frame(config.vehicle_frame)
    if not frame or frame == vehicle:
        return f"clouds are in the vehicle frame {vehicle!r} already (frame id {frame or 'empty'!r})"
    if not edges:
        return (
            f"no tf in the log: clouds in {frame!r} are taken as in the vehicle frame {vehicle!r}; give --extrinsics "
            "x,y,z,roll,pitch,yaw if the lidar is mounted elsewhere"
        )
    return f"tf places {frame!r} in {vehicle!r} (the log's /tf and /tf_static: {len(edges)} edges)"


def _length(
    path: Path,
    config: IngestConfig,
    cloud: str | None,
    pose_path_m: float | None,
    pose: str | None,
    measure: bool,
    max_frames: int,
) -> LengthCheck:
    past, future = min(config.past_m, config.memory_m), config.future_m
    needed = config.min_path_m
    base = {"needed_m": needed, "past_m": past, "future_m": future}
    windows = f"one sample needs {needed:g} m of path (past {past:g} m + future {future:g} m)"
    if pose_path_m is not None:
        path_m, source, stopped = pose_path_m, "poses", False
        where = f"the poses on {pose}"
    elif cloud is not None and measure:
        path_m, frames, stopped = _odometry_path(path, config, cloud, needed, max_frames)
        source, where = "kiss-icp", f"KISS-ICP over {frames} frames"
    else:
        why = "no cloud topic chosen" if cloud is None else "not measured"
        return LengthCheck(**base, path_m=None, source="none", enough=None, message=f"path unknown ({why}); {windows}")
    if path_m < needed and stopped:
        message = f"path unknown: at least {path_m:.1f} m ({where}, where the measurement stops); {windows}"
        return LengthCheck(**base, path_m=path_m, source=source, stopped_early=True, enough=None, message=message)
    if path_m >= needed:
        at_least = "at least " if stopped else ""
        message = f"long enough: {at_least}{path_m:.1f} m of path ({where}); {windows}"
        return LengthCheck(**base, path_m=path_m, source=source, stopped_early=stopped, enough=True, message=message)
    message = f"too short for the geometry: {path_m:.1f} m of path ({where}), {windows}; {longer_drive_advice(config)}"
    return LengthCheck(**base, path_m=path_m, source=source, stopped_early=stopped, enough=False, message=message)


def _odometry_path(
    path: Path, config: IngestConfig, cloud: str, needed_m: float, max_frames: int
) -> tuple[float, int, bool]:
    """(path m, frames used, stopped early) of KISS-ICP along ``cloud``, as ingestion would localise it."""
    cfg = replace(config, odometry="kiss-icp")
    odometry = make_odometry("kiss-icp", cfg.max_range_m, cfg.min_range_m, cfg.voxel_size_m, False, cfg.icp_threads)
    s, frames, last = 0.0, 0, None
    with open_configured_log(path, cfg, cloud) as reader:
        for frame in reader:
            if len(frame.points) < cfg.min_points:
                continue
            try:
                pose = odometry.pose(frame)
            except OdometryFailure:
                odometry.reset()
                continue
            frames += 1
            if last is not None:
                s += float(np.hypot(*(pose[:2, 3] - last[:2, 3])))
            last = pose
            if s >= needed_m or frames >= max_frames:
                return s, frames, True
    return s, frames, False
