"""``pwm convert DIR --format kitti-bin|pcd --out LOG.mcap``: a folder of lidar scans into a ROS 2 MCAP log;
``pwm convert DRIVE.bag|BAG_DIR --out LOG.mcap``: a ROS 1 bag or a ROS 2 bag folder into one."""

from __future__ import annotations

import argparse
from pathlib import Path

from cli.arguments import add_json
from cli.output import emit, progress_to
from perception.bags import convert_bag, is_bag
from perception.convert import DEFAULT_TOPIC, FORMATS, convert_folder
from perception.errors import ConversionError
from service.settings import Settings

HELP = "convert KITTI .bin or PCD scans, or a ROS 1/ROS 2 bag, into an MCAP drive log"
DESCRIPTION = (
    "Write one sensor_msgs/msg/PointCloud2 per scan (sorted by file name) into a ROS 2 MCAP log that "
    "`pwm ingest` reads. kitti-bin: KITTI velodyne .bin files (float32 x, y, z, reflectance), with "
    "SemanticKITTI .label files from --labels. pcd: PCD files (ascii, binary or binary_compressed). A ROS 1 "
    ".bag file or a ROS 2 bag folder (sqlite3 or mcap storage; no --format) has its PointCloud2, Odometry, "
    "PoseStamped and tf messages rewritten as ROS 2 messages of the same topics."
)


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", type=Path, metavar="DIR|BAG", help="folder holding the scans, or a ROS bag")
    parser.add_argument("--format", choices=FORMATS, help="scan file format (not for a bag)")
    parser.add_argument("--out", required=True, type=Path, metavar="LOG.mcap", help="MCAP log to write")
    parser.add_argument("--labels", type=Path, metavar="DIR", help="folder of SemanticKITTI .label files (same stems)")
    parser.add_argument("--hz", type=float, default=10.0, help="scan rate used for the time stamps (default 10)")
    parser.add_argument("--topic", default=DEFAULT_TOPIC, help=f"point-cloud topic (default {DEFAULT_TOPIC})")
    parser.add_argument("--force", action="store_true", help="replace LOG.mcap when it exists")
    add_json(parser, "the report")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    if is_bag(args.source):
        return _run_bag(args)
    if args.format is None:
        raise ConversionError(f"{args.source} is not a ROS bag: pass --format ({', '.join(FORMATS)}) for a scan folder")
    with progress_to("convert", unit="scan") as on_progress:
        report = convert_folder(
            args.source,
            args.out,
            args.format,
            labels_dir=args.labels,
            hz=args.hz,
            topic=args.topic,
            overwrite=args.force,
            on_progress=on_progress,
        )
    line = (
        f"wrote {report.out}: {report.frames} scans, {report.points} points, "
        f"labels {'yes' if report.labels else 'no'}, {report.bytes / 2**20:.1f} MiB in {report.seconds:.1f} s"
    )
    emit(report, args.json, line)
    return 0


def _run_bag(args: argparse.Namespace) -> int:
    if args.format is not None or args.labels is not None:
        raise ConversionError("--format and --labels are for scan folders; a bag is converted as it is")
    with progress_to("convert", unit="msg") as on_progress:
        report = convert_bag(args.source, args.out, overwrite=args.force, on_progress=on_progress)
    line = (
        f"wrote {report.out}: {report.point_clouds} clouds, {report.messages} messages on {', '.join(report.topics)} "
        f"from a {report.kind.upper()} bag, {report.bytes / 2**20:.1f} MiB in {report.seconds:.1f} s"
    )
    emit(report, args.json, line)
    return 0
