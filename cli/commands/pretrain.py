"""``pwm pretrain``: train the base models pwm ships on randomised simulated drives (resumable)."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

from cli.arguments import add_json, given, positive_int
from cli.output import advance, emit, progress_bar
from service.settings import Settings

HELP = "pretrain the base road labeller, stage 1 and world model on simulated drives (resumable)"
DESCRIPTION = (
    "Simulate --drives labelled drives through randomised worlds, ingest them into a replay buffer "
    "of its own under --out, train the road labeller, stage 1 (then regenerate x_star) and the world model "
    "with the service's recipe, and score the world model on held-out simulated drives every --eval-every "
    "steps (the learning curve). Everything, and the run's record pretrain.json, stays in --out: run the "
    "same command again to resume (finished stages are skipped, the world model continues its last "
    "checkpoint; a larger --steps trains on). `pwm pretrain --out DIR --export PKG_DIR` writes the models "
    "for shipping. Uses CUDA when present. Run it at low priority: nice -n 19."
)


# The flags that set a field of the plan: (flag, plan field, type, help). A flag left out keeps a resumed run's
# own value (or the plan's default); each is declared and read back from its one row.
PLAN_FLAGS: tuple[tuple[str, str, Callable[[str], object], str], ...] = (
    ("--drives", "drives", positive_int, "simulated training drives (default 24)"),
    ("--duration", "duration_s", float, "seconds per drive (default 30)"),
    ("--steps", "world_steps", positive_int, "world-model optimiser steps of the whole run (default 3000)"),
    ("--eval-every", "eval_every", positive_int, "world-model steps between held-out scorings (default 250)"),
    ("--preset", "preset", str, "world-model preset (default bev64-s2d)"),
    ("--labeller-steps", "labeller_steps", positive_int, "road-labeller optimiser steps (default 600)"),
    ("--stage1-steps", "stage1_steps", positive_int, "stage-1 structure and texture steps each (default 200)"),
)


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="the run's folder (created)")
    for flag, field, kind, text in PLAN_FLAGS:
        # Named after the flag in the help, as argparse would name it.
        parser.add_argument(flag, dest=field, type=kind, metavar=flag[2:].upper().replace("-", "_"), help=text)
    parser.add_argument(
        "--export",
        type=Path,
        metavar="PKG_DIR",
        help="instead of training: write the run's models as a base-model folder (e.g. worldmodel/base): fp16 "
        "world-model weights when they score as fp32 on the held-out drives, manifest.json, MODEL_CARD.md",
    )
    add_json(parser, "the run's record")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    from service.pretrain import PretrainPlan, run_pretraining, saved_plan

    if args.export is not None:
        return _export(args, settings)
    values = given(**{field: getattr(args, field) for _, field, _, _ in PLAN_FLAGS})
    # A resumed run keeps its own plan; flags given again override it (and must agree with its fixed part).
    plan = PretrainPlan.model_validate({**saved_plan(args.out), **values})
    with progress_bar(None, "pretrain", unit="step") as bar:
        record = run_pretraining(settings, plan, args.out, lambda stage, done, total: advance(bar, done, total, stage))
    last = record.curve[-1] if record.curve else {}
    line = f"pretrained to step {record.world_model['step'] if record.world_model else 0} in {args.out}" + (
        f"; held-out unobserved mean-of-{plan.eval_samples}: "
        + ", ".join(f"{k} {v['unobserved_mean']}" for k, v in last.get("held_out", {}).items())
        if last
        else ""
    )
    emit(record, args.json, line)
    return 0


def _export(args: argparse.Namespace, settings: Settings) -> int:
    from service.base_export import export_base_models

    manifest = export_base_models(settings, args.out, args.export)
    total = sum(f.bytes for m in manifest.models for f in m.files)
    models = ", ".join(f"{m.kind} {m.version}" for m in manifest.models)
    line = f"wrote {models} to {args.export} ({total / 2**20:.1f} MiB)"
    emit(manifest, args.json, line)
    return 0
