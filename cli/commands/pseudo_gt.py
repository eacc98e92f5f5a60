"""``pwm pseudo-gt regenerate``: write x_star for the replay buffer with the current stage-1 model."""

from __future__ import annotations

import argparse
from typing import Any

from cli.arguments import add_action, add_actions
from cli.output import advance, emit, progress_bar
from service.settings import Settings

HELP = "pseudo ground truth (stage 1): regenerate x_star in the replay buffer"
DESCRIPTION = (
    "Pseudo ground truth x_star fills what even past + future never observed. Train stage 1 "
    "with `pwm train --stage pseudo-gt`; then regenerate x_star for the buffer with this command."
)


def register(parser: argparse.ArgumentParser) -> None:
    actions = add_actions(parser)
    regen = add_action(
        actions,
        "regenerate",
        run,
        "write x_star for stale (default) or all buffer entries",
        json="the report",
        description="Fill x_full of every selected buffer entry with the promoted stage-1 model and store the "
        "result as x_star tagged with that model's version. --stale (default) selects entries without x_star "
        "or with an older version, so running it twice writes nothing the second time; --all rewrites every "
        "entry. Entries whose blob is missing or corrupt are reported and skipped.",
    )
    which = regen.add_mutually_exclusive_group()
    which.add_argument("--stale", dest="mode", action="store_const", const="stale", help="only stale entries")
    which.add_argument("--all", dest="mode", action="store_const", const="all", help="every entry")
    regen.add_argument(
        "--model-version",
        dest="model_version",
        metavar="VERSION",
        default=None,
        help="stage-1 version (or checkpoint folder) to use instead of the promoted one",
    )
    regen.set_defaults(mode="stale")


def run(args: argparse.Namespace, settings: Settings) -> int:
    from service.pseudo_gt import regenerate  # lazy: keeps torch out of unrelated commands' start-up
    from service.runtime import open_runtime

    with progress_bar(None, "x_star", unit="sample") as bar, open_runtime(settings) as rt:

        def on_progress(update: dict[str, Any]) -> None:
            advance(bar, update["done"], update["total"])

        report = regenerate(rt, mode=args.mode, version=args.model_version, on_progress=on_progress)
    skipped = report["skipped"]
    line = (
        f"x_star {report['mode']}: {report['processed']}/{report['candidates']} written, {len(skipped)} skipped, "
        f"version {report['version']}, {report['samples_per_s']:.1f} samples/s"
    )
    for item in skipped[:10]:
        line += f"\n  skipped sample {item['id']}: {item['reason']}"
    if len(skipped) > 10:
        line += f"\n  ... and {len(skipped) - 10} more"
    emit(report, args.json, line)
    return 0
