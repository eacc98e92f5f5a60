"""``pwm train``: train the world model (stage 2, default) or the pseudo-ground-truth models (stage 1)."""

from __future__ import annotations

import argparse
from typing import Any

from service.cli.output import Subparsers, emit, progress_bar
from service.settings import Settings


def register(sub: Subparsers) -> None:
    parser = sub.add_parser(
        "train",
        help="train the world model (or stage 1) on the replay buffer",
        description="Stage `world-model` trains the HVAE on the buffer's training split (x_star where present, "
        "else x_full), publishes the checkpoint under <data>/checkpoints/world-model/<version>/ and registers it "
        "(the first world model is promoted). Stage `pseudo-gt` trains the stage-1 structure and texture models. "
        "Runs on CUDA when present, else on the CPU (preset bev64-cpu trains usefully in minutes). Under "
        "`torchrun --nproc_per_node N $(which pwm) train ...` it trains with DistributedDataParallel.",
    )
    parser.add_argument("--stage", choices=["world-model", "pseudo-gt"], default="world-model")
    parser.add_argument("--preset", help="architecture preset (world model): bev256-paper, bev128, bev64-cpu, tiny")
    parser.add_argument("--steps", type=int, help="total optimiser steps (default: settings)")
    parser.add_argument("--resume", action="store_true", help="continue the newest run of this preset exactly")
    parser.add_argument("--init-from", help="fine-tune from a checkpoint folder, a version, or 'current'")
    parser.add_argument("--no-register", action="store_true", help="do not record the result in the registry")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    if args.steps is not None and args.steps < 1:
        raise ValueError(f"--steps must be positive, got {args.steps}")
    if args.stage == "pseudo-gt":
        from service.pseudo_gt import train_stage1

        summary: dict[str, Any] = train_stage1(settings, steps=args.steps, resume=args.resume)
        emit(summary, args.json, f"stage 1 trained: version {summary['version']}  ({summary['seconds']:.1f} s)")
        return 0

    from service.training import train_stage2

    bar = progress_bar(args.steps or settings.worldmodel.steps, "train", unit="step")

    def on_progress(p: Any) -> None:
        bar.n = p.step
        bar.set_postfix(loss=f"{p.loss:.4f}", kl=f"{p.kl_prior + p.kl_match:.4f}", refresh=False)
        bar.refresh()

    try:
        summary = train_stage2(
            settings,
            steps=args.steps,
            preset=args.preset,
            resume=args.resume,
            init_from=args.init_from,
            on_progress=on_progress,
            register=not args.no_register,
        )
    finally:
        bar.close()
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
