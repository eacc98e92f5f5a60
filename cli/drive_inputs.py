"""The drive-log argument of ``pwm ingest``, ``pwm evaluate --log`` and ``pwm predict``: an MCAP log, or a ROS
bag that ``service.drive_inputs`` converts once into the data folder (with a progress bar on a terminal)."""

from __future__ import annotations

import argparse
from pathlib import Path

from cli.output import progress_to
from perception.bags import is_bag
from service.drive_inputs import drive_log, with_topics
from service.settings import Settings

METAVAR = "LOG.mcap|BAG"
HELP = "the drive log: an MCAP file, a ROS 1 .bag file or a ROS 2 bag folder (converted once into <data-dir>/converted)"


def add_drive_log(parser: argparse.ArgumentParser) -> None:
    """The positional drive-log argument (``args.log``); read it with ``drive_log_arg``."""
    parser.add_argument("log", type=Path, metavar=METAVAR, help=HELP)


def add_topic_flags(parser: argparse.ArgumentParser, extrinsics: bool = True) -> None:
    """``--topic``, ``--pose-topic`` and (with ``extrinsics``) ``--extrinsics``, the same on every command that
    reads a drive; ``with_topic_flags`` folds them into the settings."""
    parser.add_argument("--topic", help="point-cloud topic (needed when the log has several; `pwm inspect` lists them)")
    parser.add_argument(
        "--pose-topic",
        help="pose topic (nav_msgs/Odometry, geometry_msgs/PoseStamped or foxglove.PoseInFrame; needed with "
        "--poses log when the log has several)",
    )
    if extrinsics:
        parser.add_argument(
            "--extrinsics",
            metavar="X,Y,Z,ROLL,PITCH,YAW",
            help="where the lidar sits on the vehicle, for a log without tf: metres and degrees (sensor frame in "
            "the vehicle frame); replaces the log's tf for the clouds",
        )


def with_topic_flags(args: argparse.Namespace, settings: Settings) -> Settings:
    """The settings with the ``add_topic_flags`` flags the user gave (the rest keep the settings' values)."""
    return with_topics(
        settings,
        topic=getattr(args, "topic", None),
        pose_topic=getattr(args, "pose_topic", None),
        extrinsics=getattr(args, "extrinsics", None),
    )


def drive_log_arg(path: str | Path, settings: Settings) -> Path:
    """The MCAP log to read for ``path``: itself, or the (cached) conversion of the ROS bag it names."""
    if not is_bag(Path(path)):
        return Path(path)  # no "convert bag" bar flashing on a terminal for an MCAP log
    with progress_to("convert bag", unit="msg") as on_progress:
        return drive_log(Path(path), settings, on_progress)
