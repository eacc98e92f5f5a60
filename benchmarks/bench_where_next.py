"""Does choosing drives by the where-next ranking make the model better faster than choosing them at random?

The active-learning benchmark of issue 28 (``python -m benchmarks where_next [--quick]``), on the simulator:

- a start model: the service's first round on drives of one kind of world (Manhattan grids), with drives of
  other worlds in the validation split (what the promotion gate scores on: the full plan gates like the product,
  64 states of a ``random``, a suburban and a rural drive, 8 samples, a 1-point margin);
- a pool of candidate drives through varied worlds: more grids like the start's, draws of the ``random`` family,
  the named suburban and rural styles and the ``random-holdout`` family (industrial desert), each with its scan:
  the drive's first ``scan_s`` seconds;
- held-out drives of those worlds at seeds no other drive uses, scored after every addition with the service's
  Table 3 (mean-of-N road IoU on the cells unobserved in the past, ``service.continual.score_states``);
- two arms from the same start (its data folder copied): *ranked* adds the candidate the service ranks first
  (the where-next map of the scans, ``service.where_next.compute_map``, recomputed after every addition, under
  the ``where_next`` settings: ``PWM_WHERE_NEXT__MEASURE`` and ``PWM_WHERE_NEXT__DENSITY_WEIGHT`` choose the
  ranking, as they would the service's); *random* adds them in a seeded random order. Each addition is ingested
  and trained by the service's worker, with the round it starts (``benchmarks._where_next_arms``). Both arms use
  the same settings and seeds.

Seeds: seed ``s`` sets the training seed (``worldmodel.seed``) of both arms and the random arm's order; the start
model is the same for every seed. Printed: both learning curves (mean and spread over seeds), the acceptance check
(the ranked arm reaches the random arm's final score with at most 60 % of its drives, or is at least 3 points
higher at equal drives, averaged over the curve and the seeds), the process CPU time of the whole run in CPU hours,
and the PNG ``docs/where-next-curves.png`` (quick mode: ``docs/where-next-curves-quick.png``).
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from benchmarks._results import REPO, record
from benchmarks._where_next_arms import Curve, ScanRanker, build_start, random_chooser, ranked_chooser, run_arm
from benchmarks._where_next_data import DriveSpec, World, candidates, held_out, simulate
from benchmarks._where_next_plot import draw_curves
from service.settings import Settings, load_settings

MATCH_SHARE, GAP_POINTS = 0.6, 3.0
# tiny at the recipe's 2e-3 still predicts no road after 300 steps (held-out unobserved IoU 0.5); at 1e-2 it
# reaches 68 (two 16 s grid drives, 300 steps, N = 4), so both arms train at 1e-2.
LR = 1e-2


@dataclass(frozen=True)
class Plan:
    spec: DriveSpec
    start: tuple[World, ...]
    val: tuple[World, ...]
    pool: tuple[World, ...]
    held_out: tuple[World, ...]
    held_states: int  # per held-out drive
    adds: int  # drives each arm adds
    seeds: tuple[int, ...]
    preset: str
    start_steps: int  # the start round's HVAE steps
    round_steps: int  # HVAE steps of each later round
    stage1_steps: int
    gate_n: int
    gate_states: int
    gate_margin: float  # the gate's allowed drop below the best promoted model (fraction)
    n: int  # samples per held-out state
    rank_n: int  # where-next samples per scan state
    rank_states: int  # where-next states per scan


QUICK = Plan(
    spec=DriveSpec(duration_s=10.0, scan_s=6.0, size_m=300.0, beams=16),
    start=(("grid", 11),),
    val=(("random", 21),),
    pool=(("grid", 31), ("grid", 32), ("random-holdout", 33), ("rural", 34)),
    held_out=(("random-holdout", 51), ("rural", 52)),
    held_states=6,
    adds=3,
    seeds=(0,),
    preset="tiny",
    start_steps=250,
    round_steps=20,
    stage1_steps=2,
    gate_n=2,
    gate_states=4,
    gate_margin=0.05,
    n=4,
    rank_n=4,
    rank_states=4,
)
FULL = Plan(
    spec=DriveSpec(duration_s=16.0, scan_s=7.0, size_m=300.0, beams=16),
    start=(("grid", 11), ("grid", 12)),
    val=(("random", 21), ("suburban", 22), ("rural", 23)),
    pool=(
        ("grid", 31),
        ("grid", 32),
        ("grid", 33),
        ("grid", 34),
        ("random", 35),
        ("random", 36),
        ("random", 37),
        ("random", 38),
        ("suburban", 39),
        ("rural", 40),
        ("random-holdout", 41),
        ("random-holdout", 42),
    ),  # fmt: skip
    held_out=(("grid", 51), ("random", 52), ("random", 53), ("suburban", 54), ("rural", 55), ("random-holdout", 56)),
    held_states=8,
    adds=8,
    seeds=(0, 1, 2),
    preset="tiny",
    start_steps=300,
    round_steps=40,
    stage1_steps=5,
    gate_n=8,
    gate_states=64,
    gate_margin=0.01,  # the product's default
    n=8,
    rank_n=8,
    rank_states=8,
)


def arm_settings(data_dir: Path, plan: Plan, seed: int) -> Settings:
    """What every arm (and the start round, and the scan buffer) runs under: a small preset and short rounds."""
    return load_settings(
        data_dir=data_dir,
        perception={"grid_size": 64, "past_m": 20.0, "future_m": 20.0, "memory_m": 60.0, "stride_m": 2.0},
        worldmodel={"preset": plan.preset, "batch_size": 8, "device": "cpu", "num_threads": 1, "seed": seed, "lr": LR},
        scheduler={
            "min_new_samples": 1,  # every added drive starts a round
            "steps_per_round": plan.round_steps,
            "bootstrap_steps": plan.start_steps,
            "stage1_steps_per_round": plan.stage1_steps,
            "checkpoint_every": plan.round_steps,
            "eval_samples": plan.gate_n,
            "eval_max_states": plan.gate_states,
            "idle_training": False,  # one round per drive, so both arms train alike
            "poll_s": 0.05,
            # The quick plan's gate scores 4 states of one drive with 2 samples: two equal models differ by several
            # points there, and at the product's 1-point margin it rejected 5 of 6 rounds, so that plan allows 5.
            # The full plan gates like the product (64 states of 3 drives, 8 samples, 1 point).
            "promotion_margin": plan.gate_margin,
        },
        road_labeller={"mode": "geometric"},  # simulated drives carry labels: no labeller rounds
        pseudo_gt={"mode_score_states": 4, "structure_batch": 4, "texture_batch": 4, "regenerate_batch": 8},
        base_models={"enabled": False},  # the start model is the benchmark's own, trained on grids only
        where_next={"enabled": False, "samples": plan.rank_n, "states_per_log": plan.rank_states},
        threads={"worker": 1},
    )


def _log(line: str) -> None:
    print(line, flush=True)


def main(quick: bool) -> None:
    plan = QUICK if quick else FULL
    # Each later round's HVAE steps, for the learnability question of docs/where-next.md (is a chosen drive learnt
    # within its round?): both arms alike, recorded with the figures.
    if steps := os.environ.get("PWM_BENCH_WHERE_NEXT_ROUND_STEPS"):
        plan = replace(plan, round_steps=int(steps))
    cpu0, wall0 = time.process_time(), time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="pwm-where-next-") as tmp:
        root = Path(tmp)
        drives = root / "drives"
        drives.mkdir()
        base = arm_settings(root / "start", plan, plan.seeds[0])
        pool = candidates(drives, plan.pool, plan.spec)
        held = held_out(drives, plan.held_out, plan.spec, base, plan.held_states)
        start_logs = [simulate(drives, w, plan.spec) for w in plan.start]
        val_logs = [simulate(drives, w, plan.spec) for w in plan.val]
        _log(
            f"drives: {len(pool)} candidates of {plan.spec.duration_s:g} s (scans {plan.spec.scan_s:g} s), "
            f"{len(plan.held_out)} held-out drives -> {len(held.x_past)} states; simulated and ingested in "
            f"{time.perf_counter() - wall0:.0f} s"
        )
        snapshot = root / "start-snapshot"
        version = build_start(base, start_logs, val_logs, snapshot)
        _log(
            f"start model {version} (preset {plan.preset}, {plan.start_steps} steps on {len(start_logs)} grid drives);"
            f" later rounds {plan.round_steps} steps"
        )
        ranker = ScanRanker(arm_settings(root / "scans", plan, plan.seeds[0]), pool)
        wn = ranker.settings.where_next
        _log(f"ranking: where_next.measure {wn.measure}, where_next.density_weight {wn.density_weight:g}")
        _log("scan states per candidate: " + ", ".join(f"{c.name} {ranker.states[c.scan.name]}" for c in pool))
        curves: list[Curve] = []
        try:
            for seed in plan.seeds:
                settings = arm_settings(root / "arm", plan, seed)
                for arm, choose in (("ranked", ranked_chooser(ranker, _log)), ("random", random_chooser(seed, pool))):
                    curve = Curve(arm, seed)
                    curves.append(run_arm(curve, settings, snapshot, pool, choose, held, plan.adds, plan.n, _log))
        finally:
            ranker.close()
    cpu_h = (time.process_time() - cpu0) / 3600
    report(plan, curves, cpu_h, time.perf_counter() - wall0, quick, ranking_of(ranker.settings))


def ranking_of(settings: Settings) -> dict[str, object]:
    """The where-next settings the ranked arm ranked by (what tells two runs of the benchmark apart)."""
    return {"measure": settings.where_next.measure, "density_weight": settings.where_next.density_weight}


@dataclass(frozen=True)
class Acceptance:
    """Issue 28's check on the curves (each (seeds, drives + 1), IoU points), averaged over the seeds."""

    target: float  # the random arm's final score
    improved: bool  # the random arm rose above its start (else "reaching" its final score says nothing)
    match: int | None  # fewest added drives at which the ranked arm's mean reaches ``target``
    share: float | None  # ``match`` over the drives the random arm added
    mean_gap: float  # ranked minus random at equal drives, over every added drive and seed
    gap_spread: float  # std over seeds of each seed's mean gap

    @property
    def passed(self) -> bool:
        return (self.share is not None and self.share <= MATCH_SHARE) or self.mean_gap >= GAP_POINTS


def acceptance(ranked: np.ndarray, rand: np.ndarray) -> Acceptance:
    """The ranked arm reaches the random arm's final score with at most 60 % of its drives, or is at least 3
    points higher at equal drives; both on the means over seeds."""
    adds = rand.shape[1] - 1
    target = float(rand[:, -1].mean())
    improved = target > float(rand[:, 0].mean())
    reached = [k for k in range(1, adds + 1) if improved and ranked[:, k].mean() >= target]
    match = reached[0] if reached else None
    gaps = ranked[:, 1:] - rand[:, 1:]
    return Acceptance(
        target=target,
        improved=improved,
        match=match,
        share=None if match is None else match / adds,
        mean_gap=float(gaps.mean()),
        gap_spread=float(gaps.mean(axis=1).std()),
    )


def _stack(curves: list[Curve], arm: str) -> np.ndarray:
    return np.array([c.scores for c in curves if c.arm == arm], dtype=np.float64)


def report(
    plan: Plan, curves: list[Curve], cpu_h: float, wall_s: float, quick: bool, ranking: dict[str, object]
) -> None:
    """The table, the acceptance check, the cost, the recorded figures and the PNG."""
    ranked, rand = _stack(curves, "ranked"), _stack(curves, "random")
    seeds = len(ranked)
    _log(
        f"\nheld-out road IoU (unobserved, mean of {plan.n}), mean ± std over {seeds} seed(s), "
        f"{len(plan.pool)} candidates"
    )
    _log(f"{'drives':>6} {'ranked':>14} {'random':>14} {'ranked-random':>14}")
    for k in range(plan.adds + 1):
        gap = ranked[:, k] - rand[:, k]
        _log(
            f"{k:>6} {ranked[:, k].mean():>7.1f} ± {ranked[:, k].std():<4.1f} {rand[:, k].mean():>7.1f} ± "
            f"{rand[:, k].std():<4.1f} {gap.mean():>+8.1f} ± {gap.std():<4.1f}"
        )
    for c in curves:
        _log(f"  {c.arm:6s} seed {c.seed}: {' -> '.join(c.added)} (gate: {', '.join(c.outcomes)})")
    check = acceptance(ranked, rand)
    if check.share is not None:
        reach = f"after {check.match} drives ({100 * check.share:.0f} %, target <= {100 * MATCH_SHARE:.0f} %)"
    else:
        reach = "never" if check.improved else "(not counted: the random arm did not rise above its start)"
    _log(
        f"acceptance: random arm's final score {check.target:.1f} after {plan.adds} drives; the ranked arm reaches "
        f"it {reach}; mean gap at equal drives {check.mean_gap:+.1f} points (spread over seeds {check.gap_spread:.1f},"
        f" target >= {GAP_POINTS:+.0f}): {'PASS' if check.passed else 'FAIL'}"
    )
    _log(f"cost: {cpu_h:.3f} CPU hours (process CPU time) in {wall_s / 60:.1f} min wall")
    share, mean_gap, gap_spread, target = check.share, check.mean_gap, check.gap_spread, check.target
    label = f"{ranking['measure']}, density_weight {ranking['density_weight']}, {plan.round_steps}-step rounds"
    if share is not None:  # nothing to record when the ranked arm never reached the target
        record("ranked arm: drives to reach the random arm's final score", 100 * share, "% of drives",
               baseline="acceptance limit", baseline_value=100 * MATCH_SHARE,
               note=f"{seeds} seeds, {plan.adds} added drives of {len(plan.pool)}")  # fmt: skip
    record("ranked minus random held-out IoU at equal drives", mean_gap, "IoU points", baseline="acceptance target",
           baseline_value=GAP_POINTS,
           note=f"mean over the curve and {seeds} seeds; spread {gap_spread:.1f}; ranking {label}")  # fmt: skip
    record("ranked arm final held-out IoU", ranked[:, -1].mean(), "IoU %", baseline="random arm, same run",
           baseline_value=target, note=f"unobserved cells, mean of {plan.n}")  # fmt: skip
    record("where-next benchmark cost", cpu_h, "CPU hours", baseline="wall hours, same run",
           baseline_value=wall_s / 3600)  # fmt: skip
    png = REPO / "docs" / ("where-next-curves-quick.png" if quick else "where-next-curves.png")
    draw_curves(png, ranked, rand, f"held-out road IoU (unobserved, mean of {plan.n}), {seeds} seed(s)")
    _log(f"learning curves: {png}")
    run = {"plan": asdict(plan), "ranking": ranking, "curves": [asdict(c) for c in curves], "cpu_hours": cpu_h}
    _log(json.dumps(run, default=str))
