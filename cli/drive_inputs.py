"""The drive-log argument of ``pwm ingest``, ``pwm evaluate --log`` and ``pwm predict``: an MCAP log, or a ROS
bag that ``service.drive_inputs`` converts once into the data folder (with a progress bar on a terminal)."""

from __future__ import annotations

import argparse
from pathlib import Path

from cli.output import progress_to
from perception.bags import is_bag
from service.drive_inputs import drive_log
from service.settings import Settings

METAVAR = "LOG.mcap|BAG"
HELP = "the drive log: an MCAP file, a ROS 1 .bag file or a ROS 2 bag folder (converted once into <data-dir>/converted)"


def add_drive_log(parser: argparse.ArgumentParser) -> None:
    """The positional drive-log argument (``args.log``); read it with ``drive_log_arg``."""
    parser.add_argument("log", type=Path, metavar=METAVAR, help=HELP)


def drive_log_arg(path: str | Path, settings: Settings) -> Path:
    """The MCAP log to read for ``path``: itself, or the (cached) conversion of the ROS bag it names."""
    if not is_bag(Path(path)):
        return Path(path)  # no "convert bag" bar flashing on a terminal for an MCAP log
    with progress_to("convert bag", unit="msg") as on_progress:
        return drive_log(Path(path), settings, on_progress)
