"""``pwm predict``: a world model's predictions along a drive, as an MCAP that Foxglove and ROS tools open."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cli.arguments import add_json, count, non_negative, port, positive_int, positive_metres, request_from
from cli.drive_inputs import add_drive_log, add_topic_flags, drive_log_arg, with_topic_flags
from cli.output import advance, emit, progress_bar
from service.settings import Settings

_factor = non_negative("a speed factor")
_seconds = non_negative("a number of seconds")


HELP = "run the world model along a drive log and write its predictions as an MCAP for Foxglove / ROS"
DESCRIPTION = (
    "Ingests DRIVE.mcap with the model's geometry (as `pwm evaluate --log` does; nothing is stored "
    "in the replay buffer), makes a state every --every-m metres of path, samples -n worlds per state on the "
    "configured inference backend and writes --out: the ego pose as foxglove.FrameTransform (world -> "
    "base_link) on /pwm/tf (and tf2_msgs/msg/TFMessage on /tf); x_past, the mean, the per-cell standard "
    "deviation, the entropy of the mean, the mean after the model's fitted temperature (calibrated road "
    "probability) and --show sampled worlds as "
    "foxglove.Grid on /pwm/grid/* and as nav_msgs/msg/OccupancyGrid (road probability 0-100, unseen -1) on "
    "/pwm/map/*, all in the world frame at the state's pose; with --clouds also every localised sweep as "
    "foxglove.PointCloud on /pwm/cloud. Open it in Foxglove with docs/foxglove-layout.json (docs/foxglove.md). "
    "With --live the same topics are published over the Foxglove WebSocket protocol while the run goes: open "
    "Foxglove, 'Open connection' -> Foxglove WebSocket -> the URL printed."
)
EPILOG = (
    "examples: pwm predict drive.mcap --out pred.mcap | pwm predict drive.mcap --out pred.mcap "
    "--model VERSION --n 16 --every-m 2 --json | pwm predict drive.mcap --live --clouds --hold 60"
)


def register(parser: argparse.ArgumentParser) -> None:
    add_drive_log(parser)
    parser.add_argument(
        "--out", type=Path, metavar="PRED.mcap", help="where to write the MCAP (required unless --live)"
    )
    parser.add_argument("--model", help="checkpoint folder or registered version (default: the promoted model)")
    parser.add_argument(
        "-n", "--n", dest="n_samples", metavar="N", type=positive_int, default=8, help="worlds per state (default 8)"
    )
    parser.add_argument(
        "--every-m", type=positive_metres, default=5.0, metavar="M", help="metres of path between states (default 5)"
    )
    parser.add_argument(
        "--show",
        dest="shown_samples",
        type=count,
        default=3,
        metavar="K",
        help="sampled worlds with a topic of their own (default 3)",
    )
    add_topic_flags(parser)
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
    add_json(parser, "the summary")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    from service.predict_log import LiveOptions, PredictOptions, predict_log
    from service.runtime import open_runtime

    settings = with_topic_flags(args, settings)  # the log is read with the settings' topics
    live = (
        LiveOptions(host=args.host, port=args.port, speed=args.speed, wait_s=args.wait, hold_s=args.hold)
        if args.live
        else None
    )
    options = request_from(PredictOptions, args, live=live)

    bar = progress_bar(None, "predict", unit="frame")

    def on_progress(done: int, total: int | None, states: int) -> None:
        bar.set_postfix(states=states, refresh=False)
        advance(bar, done, total)

    def on_live(url: str) -> None:
        # On stderr, flushed: a viewer (or a script) needs the address before the run waits for it.
        wait = "" if args.wait == 0 else " (waiting for a viewer to subscribe)"
        bar.write(f"live view: {url}{wait}; in Foxglove: Open connection -> Foxglove WebSocket", file=sys.stderr)
        sys.stderr.flush()

    try:
        with open_runtime(settings, with_buffer=False) as rt:
            log = drive_log_arg(args.log, settings)
            result = predict_log(
                settings, log, args.out, options, registry=rt.registry, on_progress=on_progress, on_live=on_live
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
