"""``pwm where-next``: the top places to drive next, from the stored where-next map (docs/where-next.md)."""

from __future__ import annotations

import argparse

from cli.arguments import add_json, positive_int, positive_metres
from cli.output import emit
from service.settings import Settings

HELP = "the top places to drive next: where the promoted model's samples disagree most"
DESCRIPTION = (
    "Reads the where-next map a background job stores after each promoted world model: tiles of each log's "
    "odometry frame scored by the model's uncertainty over unobserved cells (where_next.measure: the entropy of "
    "the sampled roads' mean, or their mutual information), discounted by how often the log already drove there "
    "and weighted by how typical the log is (score = mean_uncertainty / (1 + visits / where_next.visit_scale) * "
    "density ** where_next.density_weight). "
    "Exit 2 when there is no map yet or a value is bad."
)
EPILOG = "Example: pwm where-next --top 5 --tile-m 20 --json"


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--top", type=positive_int, default=10, help="how many places (1 to 1000, default 10)")
    parser.add_argument(
        "--tile-m",
        type=positive_metres,
        default=None,
        help="tile side in metres: the stored map's (default) or a whole multiple of it",
    )
    add_json(parser, "the places and the map they come from")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    from service.registry import WORLD_MODEL
    from service.runtime import open_runtime
    from service.where_next import answer, check_ranking_values

    check_ranking_values(args.top, args.tile_m)  # a bad value is refused before any database is opened
    with open_runtime(settings, with_buffer=False) as rt:
        result = answer(rt.factory, rt.registry.current(WORLD_MODEL), args.top, args.tile_m)
    head = f"where next for {result.model_version} ({result.logs} logs, {result.tile_m:g} m tiles"
    head += ", STALE: another model is promoted now)" if result.stale else ")"
    lines = [head, f"{'#':>3} {'log':>5} {'score':>7} {'centre x, y (m)':>18} {'pose x, y, yaw':>24} {'seen':>5}"]
    for i, p in enumerate(result.places, 1):
        centre = f"{p.tile_centre[0]:.1f}, {p.tile_centre[1]:.1f}"
        pose = f"{p.pose[0]:.1f}, {p.pose[1]:.1f}, {p.pose[2]:.2f}" if p.pose else "-"
        lines.append(f"{i:>3} {p.log_id:>5} {p.score:>7.4f} {centre:>18} {pose:>24} {p.states_seen:>5}")
    emit(result, args.json, "\n".join(lines))
    return 0
