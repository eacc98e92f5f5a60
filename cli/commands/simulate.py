"""``pwm simulate``: drive a procedural world with a simulated spinning lidar and write the drive as MCAP."""

from __future__ import annotations

import argparse
from pathlib import Path

from cli.arguments import add_json, given
from cli.output import emit, progress_bar
from service.settings import Settings

# The names sim.randomise.WORLDS accepts, spelled out so that registering the command does not import the simulator.
WORLDS = ("grid", "suburban", "rural", "random", "random-holdout")


HELP = "simulate a lidar drive through a procedural world and write it as an MCAP log"
DESCRIPTION = (
    "Generate a seeded road world (grid: Manhattan blocks; suburban: curvy streets, cul-de-sacs "
    "and roundabouts; rural: sparse roads; random: every road, layout, material, object and sensor parameter "
    "drawn from the seed, see docs/sim-worlds.md; random-holdout: an industrial family random never draws), "
    "drive it at 5-15 m/s and write a ROS 2 MCAP log with /lidar/points (PointCloud2: x, y, z, intensity, "
    "SemanticKITTI label), /odom/ground_truth (Odometry) and the true road map as the attachment "
    "world_truth.npz. The same seed gives the same log."
)


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, metavar="PATH.mcap", help="output log file")
    parser.add_argument("--seed", type=int, default=0, help="world, route and noise seed (default 0)")
    parser.add_argument("--world", default="grid", choices=WORLDS, help="world style or family (default grid)")
    parser.add_argument("--duration", type=float, default=20.0, metavar="SECONDS", help="drive length (default 20)")
    parser.add_argument(
        "--beams",
        type=int,
        default=None,
        help="lidar beams, e.g. 16, 32 or 64 (default: 32; a random world draws its own unless this is given)",
    )
    parser.add_argument("--hz", type=float, default=10.0, help="scan rate (default 10)")
    parser.add_argument("--columns", type=int, default=None, help="azimuth steps per revolution (default 1800)")
    parser.add_argument(
        "--moving-cars",
        type=int,
        default=None,
        help="other cars driving about (default 12; a random world draws its own unless this is given)",
    )
    parser.add_argument("--size", type=float, default=None, metavar="METRES", help="world side (default 600)")
    parser.add_argument(
        "--no-labels",
        action="store_true",
        help="leave out the per-point semantic labels: an unlabelled drive, as real logs are (ground truth stays)",
    )
    add_json(parser, "the summary")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    from sim.log import SimConfig, simulate_log  # lazy: keeps the simulator out of other commands' start-up

    # Only what was given: a value left out is the world's own (sim.log: explicit values win over drawn ones).
    drawn = given(beams=args.beams, columns=args.columns, moving_cars=args.moving_cars, size_m=args.size)
    config = SimConfig.build(
        seed=args.seed, world=args.world, duration_s=args.duration, hz=args.hz, labels=not args.no_labels, **drawn
    )
    bar = progress_bar(config.frames, "simulate", unit="scan")

    def on_progress(done: int, total: int) -> None:
        bar.update(done - bar.n)

    try:
        summary = simulate_log(args.out, config, on_progress=on_progress)
    finally:
        bar.close()
    emit(
        summary,
        args.json,
        f"wrote {summary.path}: {summary.frames} scans, {summary.path_length_m:.0f} m, "
        f"{summary.points_per_frame:.0f} points/scan, {summary.world} seed {summary.seed}, "
        f"{summary.seconds:.1f} s ({summary.scans_per_s:.1f} scans/s)",
    )
    return 0
