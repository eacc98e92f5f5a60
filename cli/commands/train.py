"""``pwm train``: train the world model (stage 2, default) or the pseudo-ground-truth models (stage 1)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from cli.arguments import add_json, request_from
from cli.output import advance, emit, progress_bar
from service.errors import InvalidArgumentsError
from service.settings import Settings

HELP = "train the world model (or stage 1) on the replay buffer"
DESCRIPTION = (
    "Stage `world-model` trains the HVAE on the buffer's training split (x_star where present, "
    "else x_full), publishes the checkpoint under <data>/checkpoints/world-model/<version>/ and registers it "
    "(the first world model is promoted). Stage `pseudo-gt` trains the stage-1 structure and texture models. "
    "Stage `road-labeller` trains the learned road labeller for logs without labels on the buffer's labelled "
    "logs (and --log files), scores it on held-out logs against the geometric classifier and the promoted "
    "labeller, and promotes it only when it beats both; the buffer's samples labelled otherwise are then "
    "re-labelled. "
    "Runs on CUDA when present, else on the CPU (presets bev64-s2d, the default, and bev64-cpu train usefully "
    "in minutes). Under "
    "`torchrun --nproc_per_node N $(which pwm) train ...` it trains with DistributedDataParallel."
)


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--stage", choices=["world-model", "pseudo-gt", "road-labeller"], default="world-model")
    parser.add_argument(
        "--log",
        type=Path,
        action="append",
        default=[],
        metavar="LOG.mcap",
        help="road labeller only: a labelled log to learn from besides the buffer's labelled logs (repeatable)",
    )
    parser.add_argument(
        "--preset", help="architecture preset, world model only: bev256-paper, bev128, bev64-s2d, bev64-cpu, tiny"
    )
    parser.add_argument(
        "--steps", type=int, help="total optimiser steps (default: settings; stage 1: for each of its two models)"
    )
    parser.add_argument(
        "--resume", action="store_true", help="continue the newest run (of this preset; stage 1: its newest checkpoint)"
    )
    parser.add_argument("--init-from", help="fine-tune from a checkpoint folder, a version, or 'current'")
    parser.add_argument(
        "--no-register", action="store_true", help="do not record the result in the registry (world model only)"
    )
    add_json(parser, "the summary")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    if args.steps is not None and args.steps < 1:
        raise InvalidArgumentsError(f"--steps must be positive, got {args.steps}")
    if args.stage != "road-labeller" and args.log:
        raise InvalidArgumentsError("--log applies to --stage road-labeller only")
    if args.stage == "road-labeller":
        return _train_road_labeller(args, settings)
    from service.runtime import open_runtime
    from service.training import TrainRequest

    request = request_from(TrainRequest, args)
    if args.stage == "pseudo-gt":
        from service.pseudo_gt import train_stage1

        # Stage 1's architecture follows the buffer's grid, and service.pseudo_gt always registers its result.
        refused = [flag for flag, given in (("--preset", args.preset), ("--no-register", args.no_register)) if given]
        if refused:
            verb = "applies" if len(refused) == 1 else "apply"
            raise InvalidArgumentsError(f"{' and '.join(refused)} {verb} to --stage world-model only")
        with progress_bar(None, "stage 1", unit="step") as stage1_bar, open_runtime(settings) as rt:

            def on_stage1_progress(update: dict[str, Any]) -> None:
                if "step" in update and "steps" in update:
                    phase = f"stage 1 {update.get('phase', '')}".strip()
                    advance(stage1_bar, update["step"], update["steps"], phase)

            summary: dict[str, Any] = train_stage1(rt, request, on_progress=on_stage1_progress)
        emit(summary, args.json, f"stage 1 trained: version {summary['version']}  ({summary['seconds']:.1f} s)")
        return 0

    from service.training import train_stage2

    with (
        progress_bar(args.steps or settings.worldmodel.steps, "train", unit="step") as bar,
        open_runtime(settings) as rt,
    ):

        def on_progress(p: Any) -> None:
            bar.set_postfix(loss=f"{p.loss:.4f}", kl=f"{p.kl_prior + p.kl_match:.4f}", refresh=False)
            advance(bar, p.step, bar.total)

        summary = train_stage2(rt, request, preset=args.preset, register=not args.no_register, on_progress=on_progress)
    if "version" not in summary:  # a torchrun worker rank: rank 0 publishes and reports the result
        emit(summary, args.json, f"rank {summary['rank']} done at step {summary['steps']}")
        return 0
    status = "promoted" if summary["promoted"] else ("registered" if summary["registered"] else "not registered")
    loss = summary["final_loss"]
    line = (
        f"world model {summary['version']} ({status}): {summary['steps_run']} steps to {summary['steps']}, "
        f"loss {loss:.4f}, {summary['steps_per_s']:.2f} steps/s, {summary['skipped_updates']} skipped  "
        f"-> {summary['path']}"
        if loss is not None
        else f"world model {summary['version']} ({status}) -> {summary['path']}"
    )
    emit(summary, args.json, line)
    return 0


def _train_road_labeller(args: argparse.Namespace, settings: Settings) -> int:
    from service.road_labeller import relabel_buffer, train_road_labeller
    from service.runtime import open_runtime

    flags = (
        ("--preset", args.preset),
        ("--resume", args.resume),
        ("--init-from", args.init_from),
        ("--no-register", args.no_register),
    )
    refused = [flag for flag, given in flags if given]
    if refused:
        raise InvalidArgumentsError(f"{' and '.join(refused)} do not apply to --stage road-labeller")
    missing = [str(p) for p in args.log if not p.is_file()]
    if missing:
        raise InvalidArgumentsError(f"no such log: {', '.join(missing)}")
    with progress_bar(None, "road labeller", unit="step") as bar, open_runtime(settings) as rt:

        def on_progress(stage: str, done: int, total: int) -> None:
            advance(bar, done, total, f"road labeller: {stage}")

        summary = train_road_labeller(rt, extra_logs=args.log, steps=args.steps, on_progress=on_progress)
        if summary["promoted"]:
            summary["relabelled"] = relabel_buffer(rt)
    held = summary["held_out"]
    line = (
        f"road labeller {summary['version']} {'promoted' if summary['promoted'] else 'rejected'}: {summary['reason']}"
        f" (held-out precision {held['learned']['precision']:.1f}, recall {held['learned']['recall']:.1f}; "
        f"{summary['seconds']:.0f} s)"
    )
    if "relabelled" in summary:
        line += f"; re-labelled {summary['relabelled']['samples']} samples"
    emit(summary, args.json, line)
    return 0
