"""``pwm convert DIR --format kitti-bin|pcd --out LOG.mcap``: a folder of lidar scans into a ROS 2 MCAP log."""

from __future__ import annotations

import argparse
from pathlib import Path

from cli.output import Subparsers, emit, progress_bar
from perception.convert import DEFAULT_TOPIC, FORMATS, convert_folder
from service.settings import Settings


def register(sub: Subparsers) -> None:
    parser = sub.add_parser(
        "convert",
        help="convert KITTI .bin or PCD scans into an MCAP drive log",
        description=(
            "Write one sensor_msgs/msg/PointCloud2 per scan (sorted by file name) into a ROS 2 MCAP log that "
            "`pwm ingest` reads. kitti-bin: KITTI velodyne .bin files (float32 x, y, z, reflectance), with "
            "SemanticKITTI .label files from --labels. pcd: PCD files (ascii, binary or binary_compressed)."
        ),
    )
    parser.add_argument("source", type=Path, metavar="DIR", help="folder holding the scans")
    parser.add_argument("--format", required=True, choices=FORMATS, help="scan file format")
    parser.add_argument("--out", required=True, type=Path, metavar="LOG.mcap", help="MCAP log to write")
    parser.add_argument("--labels", type=Path, metavar="DIR", help="folder of SemanticKITTI .label files (same stems)")
    parser.add_argument("--hz", type=float, default=10.0, help="scan rate used for the time stamps (default 10)")
    parser.add_argument("--topic", default=DEFAULT_TOPIC, help=f"point-cloud topic (default {DEFAULT_TOPIC})")
    parser.add_argument("--force", action="store_true", help="replace LOG.mcap when it exists")
    parser.add_argument("--json", action="store_true", help="print the report as one JSON object")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    with progress_bar(None, "convert", unit="scan") as bar:

        def on_progress(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.n)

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
