"""``pwm predict``: a world model's predictions along a drive, as an MCAP that Foxglove and ROS tools open."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cli.arguments import port
from cli.drive_inputs import HELP, METAVAR, drive_log_arg
from cli.output import Subparsers, emit, progress_bar
from service.settings import Settings


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {value}")
    return value


def _count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {value}")
    return value


def _metres(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a distance in metres, got {text!r}") from None
    if not value > 0 or value != value or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive distance in metres, got {text}")
    return value


def _non_negative(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
    if not 0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be {what} (0 or more, finite), got {text}")
    return value


def _factor(text: str) -> float:
    return _non_negative(text, "a speed factor")


def _seconds(text: str) -> float:
    return _non_negative(text, "a number of seconds")


def register(sub: Subparsers) -> None:
    parser = sub.add_parser(
        "predict",
        help="run the world model along a drive log and write its predictions as an MCAP for Foxglove / ROS",
        description="Ingests DRIVE.mcap with the model's geometry (as `pwm evaluate --log` does; nothing is stored "
        "in the replay buffer), makes a state every --every-m metres of path, samples -n worlds per state on the "
        "configured inference backend and writes --out: the ego pose as foxglove.FrameTransform (world -> "
        "base_link) on /pwm/tf (and tf2_msgs/msg/TFMessage on /tf); x_past, the mean, the per-cell standard "
        "deviation and --show sampled worlds as "
        "foxglove.Grid on /pwm/grid/* and as nav_msgs/msg/OccupancyGrid (road probability 0-100, unseen -1) on "
        "/pwm/map/*, all in the world frame at the state's pose; with --clouds also every localised sweep as "
        "foxglove.PointCloud on /pwm/cloud. Open it in Foxglove with docs/foxglove-layout.json (docs/foxglove.md). "
        "With --live the same topics are published over the Foxglove WebSocket protocol while the run goes: open "
        "Foxglove, 'Open connection' -> Foxglove WebSocket -> the URL printed.",
        epilog="examples: pwm predict drive.mcap --out pred.mcap | pwm predict drive.mcap --out pred.mcap "
        "--model VERSION --n 16 --every-m 2 --json | pwm predict drive.mcap --live --clouds --hold 60",
    )
    parser.add_argument("log", metavar=METAVAR, type=Path, help=HELP)
    parser.add_argument(
        "--out", type=Path, metavar="PRED.mcap", help="where to write the MCAP (required unless --live)"
    )
    parser.add_argument("--model", help="checkpoint folder or registered version (default: the promoted model)")
    parser.add_argument(
        "-n", "--n", dest="n", metavar="N", type=_positive_int, default=8, help="worlds per state (default 8)"
    )
    parser.add_argument(
        "--every-m", type=_metres, default=5.0, metavar="M", help="metres of path between states (default 5)"
    )
    parser.add_argument(
        "--show", type=_count, default=3, metavar="K", help="sampled worlds with a topic of their own (default 3)"
    )
    parser.add_argument("--topic", help="point-cloud topic of the log (default: the only one in the log)")
    parser.add_argument("--seed", type=int, default=0, help="state i is sampled with seed SEED + i")
    parser.add_argument(
        "--clouds", action="store_true", help="also pass every localised sweep through on /pwm/cloud (larger files)"
    )
    live = parser.add_argument_group("live view (Foxglove WebSocket)")
    live.add_argument("--live", action="store_true", help="publish the topics over the Foxglove WebSocket protocol")
    live.add_argument("--host", default="127.0.0.1", help="address the live server binds (default 127.0.0.1)")
    live.add_argument("--port", type=port, default=8765, help="its port (default 8765, Foxglove's; 0: any free)")
    live.add_argument(
        "--speed",
        type=_factor,
        default=1.0,
        metavar="X",
        help="publish at X times the drive's pace (default 1; 0: as fast as the model goes)",
    )
    live.add_argument(
        "--wait",
        type=_seconds,
        default=None,
        metavar="S",
        help="wait at most S seconds for a viewer to subscribe before starting (default: until one does; 0: start "
        "at once, a viewer that connects later sees the run from then on)",
    )
    live.add_argument(
        "--hold", type=_seconds, default=0.0, metavar="S", help="keep serving S seconds after the drive (default 0)"
    )
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    from service.predict_log import LiveOptions, predict_log
    from service.runtime import open_runtime

    live = (
        LiveOptions(host=args.host, port=args.port, speed=args.speed, wait_s=args.wait, hold_s=args.hold)
        if args.live
        else None
    )

    bar = progress_bar(None, "predict", unit="frame")

    def on_progress(done: int, total: int | None, states: int) -> None:
        bar.total = total
        bar.n = done
        bar.set_postfix(states=states, refresh=False)
        bar.refresh()

    def on_live(url: str) -> None:
        # On stderr, flushed: a viewer (or a script) needs the address before the run waits for it.
        wait = "" if args.wait == 0 else " (waiting for a viewer to subscribe)"
        bar.write(f"live view: {url}{wait}; in Foxglove: Open connection -> Foxglove WebSocket", file=sys.stderr)
        sys.stderr.flush()

    try:
        with open_runtime(settings, with_buffer=False) as rt:
            result = predict_log(
                settings,
                drive_log_arg(args.log, settings),
                args.out,
                args.model,
                args.n,
                registry=rt.registry,
                every_m=args.every_m,
                shown_samples=args.show,
                seed=args.seed,
                topic=args.topic,
                clouds=args.clouds,
                live=live,
                on_progress=on_progress,
                on_live=on_live,
            )
    finally:
        bar.close()
    where = " and ".join(str(x) for x in (result.out, result.live_url) if x)
    line = (
        f"{result.states} states of {Path(result.log).name} ({result.n_samples} worlds each, {result.version}) -> "
        f"{where} ({len(result.topics)} topics, {result.states_per_s:.2f} states/s)"
    )
    emit(result, args.json, line)
    return 0
