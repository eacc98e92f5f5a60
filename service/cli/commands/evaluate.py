"""``pwm evaluate``: road IoU of a world model on a buffer split, in the paper's Table 3 layout."""

from __future__ import annotations

import argparse

from service.cli.output import Subparsers, emit, progress_bar
from service.settings import Settings


def register(sub: Subparsers) -> None:
    parser = sub.add_parser(
        "evaluate",
        help="Table 3 (road IoU, mean and best of N) of a world model on the replay buffer",
        description="Samples N worlds for each of up to --max-states evenly spaced states of a buffer split and "
        "prints road IoU against x_full (cells observed in x_full; 'unob.' = not observed in x_past), mean and "
        "best of N for N in 1, 2, 4, 8, 16, 32. Seeded per state, so two models compare on the same noise.",
    )
    parser.add_argument("--model", help="checkpoint folder or registered version (default: promoted)")
    parser.add_argument("-n", "--samples", type=int, default=32, help="samples per state (default 32)")
    parser.add_argument("--split", choices=["val", "train"], default="val")
    parser.add_argument("--max-states", type=int, default=64, help="states scored at most (default 64)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    from service.training import evaluate_model

    if args.samples < 1 or args.max_states < 1:
        raise ValueError("--samples and --max-states must be positive")
    bar = progress_bar(None, "evaluate", unit="state")

    def on_progress(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    try:
        result = evaluate_model(
            settings,
            args.model,
            args.samples,
            args.split,
            max_states=args.max_states,
            seed=args.seed,
            on_progress=on_progress,
        )
    finally:
        bar.close()
    emit(result, args.json, result["text"])
    return 0
