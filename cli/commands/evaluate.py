"""``pwm evaluate``: road IoU of a world model in the paper's Table 3 layout, on a buffer split or, with
``--log``, on a drive log it never saw beside two trivial baselines."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING, Any

from cli.arguments import add_json, positive_int, request_from
from cli.drive_inputs import add_topic_flags, drive_log_arg, with_topic_flags
from cli.output import advance, emit, progress_bar, progress_to
from service.errors import InvalidArgumentsError
from service.settings import Settings

if TYPE_CHECKING:
    from service.evaluation import LogEvaluation

HELP = "Table 3 (road IoU, mean and best of N) of a world model on the buffer or on a held-out drive log"
DESCRIPTION = (
    "Samples N worlds for each of up to --max-states evenly spaced states and prints road IoU "
    "against x_full (cells observed in x_full; 'unob.' = not observed in x_past), mean and best of N for N in "
    "1, 2, 4, ... up to -n. Seeded per state, so two models compare on the same noise. Without --log the "
    "states come from a split of the replay buffer. With --log DRIVE.mcap (or a ROS 1 .bag file or ROS 2 bag "
    "folder, converted once into <data-dir>/converted/) the drive is ingested into a "
    "temporary buffer (deleted afterwards; the training buffer is not touched) with the model's geometry (the "
    "BEV extent and past/future windows its checkpoint records; for older checkpoints the settings' perception "
    "values on the model's grid). Its road is labelled as a training log's: the log's own semantic labels "
    "(label source 'labels'), else the promoted learned road labeller ('learned:<version>'), else the geometric "
    "road classifier ('geometric'). A score against the last two, labels pwm's own pipeline made, carries a "
    "warning (text and the --json field label_warning): a model can agree with them and still be wrong. A drive "
    "with labels of its own is also scored against the learned labeller's road when one is promoted, side by "
    "side (--json: against_learned). Two baselines are scored on the same states: 'past only' (unseen "
    "cells are not road) and 'nearest observed cell' (each unseen cell copies the nearest observed one)."
)
EPILOG = "examples: pwm evaluate --log drive.mcap -n 8 | pwm evaluate --log drive.mcap --model VERSION --json"


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", help="checkpoint folder or registered version (default: the promoted model)")
    parser.add_argument(
        "--log", metavar="DRIVE.mcap|BAG", help="evaluate on this drive log or ROS bag instead of the buffer"
    )
    add_topic_flags(parser)
    parser.add_argument(
        "-n",
        "--n",
        "--samples",
        dest="n_samples",
        metavar="N",
        type=positive_int,
        default=32,
        help="samples per state (default 32; at most the model's max_samples)",
    )
    parser.add_argument("--split", choices=["val", "train"], default="val", help="buffer split (without --log)")
    parser.add_argument("--max-states", type=positive_int, default=64, help="states scored at most (default 64)")
    parser.add_argument("--seed", type=int, default=0, help="state i is sampled with seed SEED + i")
    add_json(parser, "the result")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    flags = {"--topic": args.topic, "--pose-topic": args.pose_topic, "--extrinsics": args.extrinsics}
    given = [flag for flag, value in flags.items() if value is not None]
    if args.log is None and given:
        raise InvalidArgumentsError(f"{given[0]} needs --log")
    if args.log is None:
        result = _on_buffer(args, settings)
        emit(result, args.json, result["text"])
        return 0
    from service.evaluation_report import render

    evaluation = _on_log(args, settings)
    emit(evaluation, args.json, render(evaluation))
    return 0


def _on_buffer(args: argparse.Namespace, settings: Settings) -> dict[str, Any]:
    from service.runtime import open_runtime
    from service.training import ScoreRequest, evaluate_model

    with progress_to("evaluate", unit="state") as on_progress, open_runtime(settings) as rt:
        return evaluate_model(rt, request_from(ScoreRequest, args), split=args.split, on_progress=on_progress)


def _on_log(args: argparse.Namespace, settings: Settings) -> LogEvaluation:
    from service.evaluation import Phase, evaluate_log
    from service.runtime import open_runtime
    from service.training import ScoreRequest

    settings = with_topic_flags(args, settings)  # the log is read with the settings' topics
    log = drive_log_arg(args.log, settings)  # a bag is converted (once) before the ingest bar starts
    bars = {"ingest": progress_bar(None, "ingest", unit="frame"), "evaluate": progress_bar(None, "evaluate", "state")}

    def on_progress(phase: Phase, done: int, total: int | None) -> None:
        if phase == "evaluate":
            bars["ingest"].close()
        advance(bars[phase], done, total)

    try:
        with open_runtime(settings, with_buffer=False) as rt:
            request = request_from(ScoreRequest, args)
            result = evaluate_log(settings, log, request, registry=rt.registry, on_progress=on_progress)
    finally:
        for bar in bars.values():
            bar.close()
    return result
