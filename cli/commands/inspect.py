"""``pwm inspect LOG``: what a drive log holds and how ``pwm ingest`` would read it, before ingesting it."""

from __future__ import annotations

import argparse

from cli.arguments import add_json, positive_metres
from cli.drive_inputs import add_drive_log, add_topic_flags, drive_log_arg, with_topic_flags
from cli.output import emit
from perception.inspect import LogInspection, TopicInfo, inspect_log
from service.ingestion import get_ingest_config
from service.settings import Settings

HELP = "list a drive log's cloud, pose and tf topics and say which ones ingestion would read, and why"
DESCRIPTION = (
    "Reads the log once (an MCAP file, a ROS 1 .bag or a ROS 2 bag folder, converted once into "
    "<data-dir>/converted/ as `pwm ingest` does) and lists each topic with its message type, message count and "
    "rate; for point-cloud topics the frame id, point fields and whether per-point labels are present; for pose "
    "topics the frame and the path they trace; the tf edges. Then the cloud and pose topics ingestion would pick "
    "and why (or that the choice is ambiguous: pass --topic / --pose-topic), how the clouds reach the vehicle "
    "frame (tf, --extrinsics or as they are), and whether the drive covers one sample's past + future windows "
    "(the perception settings', or --past-m / --future-m): measured on the pose topic, or with KISS-ICP on the "
    "clouds when there is none (stopping once the path is long enough; --no-odometry skips it)."
)
EPILOG = "examples: pwm inspect drive.mcap | pwm inspect drive.bag --json | pwm inspect drive.mcap --past-m 5"


def register(parser: argparse.ArgumentParser) -> None:
    add_drive_log(parser)
    add_topic_flags(parser)
    parser.add_argument("--poses", choices=("kiss-icp", "log"), help="odometry source ingestion would use")
    parser.add_argument("--past-m", type=positive_metres, help="past window to check the drive's length against (m)")
    parser.add_argument(
        "--future-m", type=positive_metres, help="future window to check the drive's length against (m)"
    )
    parser.add_argument(
        "--no-odometry", action="store_true", help="without a pose topic, do not measure the path with KISS-ICP"
    )
    add_json(parser, "the inspection")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    settings = with_topic_flags(args, settings)
    config = get_ingest_config(settings, odometry=args.poses, past_m=args.past_m, future_m=args.future_m)
    report = inspect_log(drive_log_arg(args.log, settings), config, measure_path=not args.no_odometry)
    emit(report, args.json, render(report))
    return 0


def _topic_line(t: TopicInfo) -> str:
    rate = f"{t.rate_hz:g} Hz" if t.rate_hz is not None else "rate n/a"
    parts = [f"  {t.topic}", f"{t.schema_name or 'no schema'} ({t.encoding})", f"{t.messages} msgs", rate]
    if t.frame_id is not None:
        parts.append(f"frame {t.frame_id or '(none)'}")
    if t.kind == "cloud":
        parts.append(f"fields {','.join(t.point_fields) or '?'}")
        if t.points is not None:
            parts.append(f"{t.points} points")
        if t.labels:
            parts.append("per-point labels")
    if t.path_length_m is not None:
        parts.append(f"path {t.path_length_m:.1f} m")
    return "  ".join(parts)


def render(report: LogInspection) -> str:
    """The inspection as a person reads it: topics by kind, then the choices and the length verdict."""
    duration = f"{report.duration_s:.1f} s" if report.duration_s is not None else "no messages"
    lines = [f"{report.log}: {report.size_bytes / 1e6:.1f} MB, {duration}, {report.status}"]
    if report.error:
        lines.append(f"  ({report.error})")
    for kind, title in (("cloud", "point clouds"), ("pose", "poses"), ("tf", "tf"), ("other", "other topics")):
        topics = [t for t in report.topics if t.kind == kind]
        lines.append(f"{title}:" + ("" if topics else " none"))
        lines.extend(_topic_line(t) for t in topics)
    if report.tf_edges:
        lines.append(f"tf edges: {', '.join(report.tf_edges)}")
    lines.append(f"cloud topic: {report.chosen_cloud or 'none'} ({report.cloud_reason})")
    lines.append(f"pose topic: {report.chosen_pose or 'none'} ({report.pose_reason})")
    lines.append(f"odometry: {report.odometry}")
    lines.append(f"frames: {report.placement}")
    labels = (
        f"the log's own (per-point labels on {report.chosen_cloud})"
        if report.labelled
        else "none in the log: the promoted learned labeller, else the geometric classifier"
    )
    lines.append(f"labels: {labels}")
    lines.append(f"length: {report.length.message}")
    return "\n".join(lines)
