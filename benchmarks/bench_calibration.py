"""Calibration of the shipped base world model's uncertainty on held-out simulated drives, where the truth is known.

The model is the shipped base world model (``worldmodel/base``, materialised as ``pwm run`` registers it). The
drives are simulated in worlds it never trained on: pretraining drove random-family worlds of seeds 1000 on; these
are the named styles and both random families at seeds 940 001 on (the fitting set) and 950 001 on (the scoring
set), ingested with the model's geometry and the simulator's poses (the benchmark scores the model, not the
odometry), road labels from the log. Evenly spaced states of each drive get N samples each (seed = state index).

Reported, each with N and the number of states:

- a reliability diagram of the samples' mean road probability on the cells unobserved in the state's past that lie
  within 5 m of the TRUE road (``sim.truth``; most unobserved cells are plainly not road and would make any model
  look calibrated), in 10 equal-width bins, and its expected calibration error (ECE; target <= 0.05);
- the Spearman rank correlation between each state's mean uncertainty (mean entropy of the samples' mean over its
  unobserved cells, ``worldmodel.uncertainty.state_uncertainty``) and its error, 1 - the mean-of-N road IoU
  against the true road on the unobserved cells (target >= 0.5);
- a temperature fitted on the fitting set (``worldmodel.calibration.fit_temperature``: least log loss, least Brier
  score, least ECE) and the ECE each gives on the scoring set, never on the set it was fitted on; and the figures
  for fewer samples (the first 4, 8, ... of the N drawn). The ECE fit is the one stored.

Quick: three drives per set (grid, suburban, rural) of 12 s in 400 m worlds, 8 states each, N = 16 (5 minutes
on a loaded 2-core box).
Full: five drives per set of 20 s, 24 states each, N = 64 (66 minutes on a 2-core box loaded ~5x; mostly
simulating the 600 m worlds), and it draws
``docs/calibration-reliability.png``. ``python -m benchmarks.bench_calibration --store`` (full mode) also writes the
fitted temperature into the shipped base model's ``state.json`` and manifest (the weights are not touched).
"""

from __future__ import annotations

import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy import stats

from benchmarks._results import REPO, record
from perception.grid import Channel
from service.settings import Settings
from worldmodel.calibration import DEFAULT_BINS, FitObjective, Reliability, fit_temperature, near_road, reliability
from worldmodel.metrics import road_iou
from worldmodel.uncertainty import binary_entropy, calibrated_probability, state_uncertainty

FIT_DRIVES = (("grid", 940_001), ("suburban", 940_002), ("rural", 940_003), ("random-holdout", 940_004),
              ("random", 940_005))  # fmt: skip
SCORE_DRIVES = (("grid", 950_001), ("suburban", 950_002), ("rural", 950_003), ("random-holdout", 950_004),
                ("random", 950_005))  # fmt: skip
NEAR_ROAD_M = 5.0
STRIDE_M = 3.0
ECE_TARGET, RANK_TARGET = 0.05, 0.5
FIGURE = REPO / "docs" / "calibration-reliability.png"
OBJECTIVES: tuple[FitObjective, ...] = ("log_loss", "brier", "ece")


@dataclass(frozen=True)
class Plan:
    drives: int  # per set, the first of FIT_DRIVES / SCORE_DRIVES
    duration_s: float
    states_per_drive: int
    n: int  # samples per state; fewer are the first of these
    world_m: float  # side of each simulated world


# Quick: 400 m worlds, as the tests simulate small worlds: generating the 600 m world was most of a drive's time.
QUICK = Plan(drives=3, duration_s=12.0, states_per_drive=8, n=16, world_m=400.0)
FULL = Plan(drives=5, duration_s=20.0, states_per_drive=24, n=64, world_m=600.0)


@dataclass(frozen=True)
class StateRecord:
    """One held-out state: its samples' road, what its past observed and the true road around it."""

    road: NDArray[np.float16]  # (N, H, W) road probability of each sample
    observed: NDArray[np.bool_]  # (H, W) observed in the past
    true_road: NDArray[np.bool_]  # (H, W)
    scored: NDArray[np.bool_]  # (H, W) unobserved and within NEAR_ROAD_M of the true road


def _base_model(root: Path) -> Path:
    """The shipped base world model materialised as an ordinary checkpoint folder (as ``pwm run`` does)."""
    from service.base_models import WORLD_MODEL, default_base_dir, materialise, read_manifest, verify_files

    base = default_base_dir()
    entry = read_manifest(base).entry(WORLD_MODEL)
    if entry is None:
        raise SystemExit("bench_calibration: no shipped base world model")
    verify_files(base, entry)
    settings = Settings.model_validate({"data_dir": root / "var"})
    return materialise(base, entry, settings)


def collect(model_dir: Path, drives: tuple[tuple[str, int], ...], plan: Plan, folder: Path) -> list[StateRecord]:
    """Simulate, ingest and sample ``drives``; one record per chosen state."""
    from perception.ingest import ingest_log
    from service.evaluation import log_ingest_config
    from sim.log import SimConfig, simulate_log
    from sim.truth import read_truth
    from worldmodel.model import WorldModel

    model = WorldModel.load(model_dir, device="cpu")
    settings = Settings.model_validate({"data_dir": folder / "var"})
    config, _ = log_ingest_config(settings, model_dir, model.grid_size)
    # One state every STRIDE_M: the states scored are a few evenly spaced ones, and cutting a state per metre (the
    # training stride) was most of a drive's time.
    config = replace(config, odometry="log", stride_m=STRIDE_M)
    cell_m = config.grid.extent_m / config.grid.size
    records: list[StateRecord] = []
    for world, seed in drives:
        started = time.perf_counter()
        path = folder / f"{world}-{seed}.mcap"
        simulate_log(path, SimConfig(world=world, seed=seed, duration_s=plan.duration_s, size_m=plan.world_m))
        truth = read_truth(path)
        if truth is None:
            raise SystemExit(f"bench_calibration: {path.name} carries no world truth")
        states = []
        with ingest_log(path, config) as run:
            for sample in run:
                road = truth.true_road(sample.meta.pose_xy_yaw, config.grid)[Channel.ROAD] > 0.5
                states.append((sample.x_past, road))
        picks = np.unique(np.linspace(0, len(states) - 1, min(plan.states_per_drive, len(states))).astype(int))
        for index in picks:
            x_past, road = states[int(index)]
            observed = x_past[Channel.OBSERVED] > 0.5
            samples = model.sample(x_past, plan.n, seed=int(index))[:, 0]
            scored = near_road(road, cell_m, NEAR_ROAD_M) & ~observed
            records.append(StateRecord(samples.astype(np.float16), observed, road, scored))
        print(
            f"  {world}-{seed}: {len(states)} states, {len(picks)} sampled (N = {plan.n}) in "
            f"{time.perf_counter() - started:.1f} s",
            flush=True,
        )
    return records


def scored_cells(records: list[StateRecord], n: int) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """The mean road probability of the first ``n`` samples and the truth, on every state's scored cells."""
    means = [r.road[:n].astype(np.float32).mean(axis=0)[r.scored] for r in records]
    truths = [r.true_road[r.scored] for r in records]
    return np.concatenate(means), np.concatenate(truths)


def rank_correlation(records: list[StateRecord], n: int, temperature: float) -> tuple[float, int]:
    """Spearman's rho between each state's mean unobserved entropy and its error (1 - unobserved IoU vs truth),
    over the states where that IoU is defined, and how many those are."""
    uncertainty, error = [], []
    for r in records:
        road = r.road[:n].astype(np.float32)
        iou = road_iou(road, r.true_road, ~r.observed)
        if np.all(np.isnan(iou)):
            continue
        mean = calibrated_probability(road.mean(axis=0), temperature)
        uncertainty.append(state_uncertainty(binary_entropy(mean), r.observed))
        error.append(1.0 - float(np.nanmean(iou)))
    if len(error) < 3:
        return float("nan"), len(error)
    rho = stats.spearmanr(uncertainty, error).statistic
    return float(rho), len(error)


def sample_counts(n: int) -> list[int]:
    return [c for c in (4, 8, 16, 32, 64) if c <= n] or [n]


def _verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def report(fit: list[StateRecord], score: list[StateRecord], plan: Plan) -> tuple[float, Reliability, Reliability]:
    """Print the table for every sample count and fit objective; returns the temperature fitted (by the default
    objective, ECE) at N and the scoring set's diagrams at N before and after it."""
    print(
        f"scored cells: unobserved in the past, within {NEAR_ROAD_M:g} m of the true road; ECE over "
        f"{DEFAULT_BINS} equal-width bins; T fitted on {len(fit)} states, ECE and rho on {len(score)} others"
    )
    head = "".join(f" {'T ' + o:>12} {'ECE':>6}" for o in OBJECTIVES)
    print(f"  {'N':>3} {'cells':>7} {'ECE T=1':>8}{head} {'rho T=1':>8} {'rho T':>6} {'states':>6}")
    result: tuple[float, Reliability, Reliability] | None = None
    for n in sample_counts(plan.n):
        fit_p, fit_t = scored_cells(fit, n)
        p, t = scored_cells(score, n)
        raw = reliability(p, t)
        fitted = {o: fit_temperature(fit_p, fit_t, o) for o in OBJECTIVES}
        tuned = {o: reliability(calibrated_probability(p, temp), t) for o, temp in fitted.items()}
        temperature = fitted["ece"]
        rho_raw, counted = rank_correlation(score, n, 1.0)
        rho_fit, _ = rank_correlation(score, n, temperature)
        cols = "".join(f" {fitted[o]:>12.2f} {tuned[o].ece:>6.3f}" for o in OBJECTIVES)
        print(f"  {n:>3} {p.size:>7} {raw.ece:>8.4f}{cols} {rho_raw:>8.3f} {rho_fit:>6.3f} {counted:>6}")
        if n != plan.n:
            continue
        result = (temperature, raw, tuned["ece"])
        best = min(raw.ece, tuned["ece"].ece)
        note = f"N = {n}, {len(score)} scoring states ({counted} with IoU), {p.size} cells, {DEFAULT_BINS} bins"
        record("ECE near the true road, T = 1", raw.ece, "", baseline="target", baseline_value=ECE_TARGET,
               note=note)  # fmt: skip
        record(f"ECE near the true road, T = {temperature:.2f} (ECE fit on other drives)", tuned["ece"].ece,
               "", baseline="ECE at T = 1, same cells", baseline_value=raw.ece, note=note)  # fmt: skip
        record("rank correlation state uncertainty / error", rho_raw, "Spearman rho", baseline="target",
               baseline_value=RANK_TARGET, note=note)  # fmt: skip
        print(
            f"  at N = {n}: ECE {best:.4f} (target <= {ECE_TARGET}: {_verdict(best <= ECE_TARGET)}); rank "
            f"correlation {rho_raw:.3f} (target >= {RANK_TARGET}: {_verdict(rho_raw >= RANK_TARGET)})"
        )
    if result is None:
        raise SystemExit("bench_calibration: no sample count measured")
    return result


def draw(raw: Reliability, tuned: Reliability, temperature: float, title: str, path: Path) -> None:
    """The reliability diagram: share of true road against mean predicted probability per bin, before and after
    the temperature, the diagonal, and the bins' cell counts as bars."""
    from PIL import Image, ImageDraw, ImageFont

    width, height, left, top, side = 760, 640, 80, 50, 460
    image = Image.new("RGB", (width, height), "white")
    pen = ImageDraw.Draw(image)
    font = ImageFont.load_default()

    def xy(p: float, q: float) -> tuple[float, float]:
        return left + p * side, top + (1.0 - q) * side

    pen.rectangle([xy(0, 1), xy(1, 0)], outline=(0, 0, 0))
    for tick in np.linspace(0, 1, 6):
        x, y = xy(float(tick), 0.0)
        pen.text((x - 8, y + 6), f"{tick:.1f}", fill=(0, 0, 0), font=font)
        x, y = xy(0.0, float(tick))
        pen.text((x - 30, y - 6), f"{tick:.1f}", fill=(0, 0, 0), font=font)
    pen.line([xy(0, 0), xy(1, 1)], fill=(150, 150, 150), width=1)
    counts = raw.counts.astype(float)
    bar_top = top + side + 40
    for i, c in enumerate(counts):
        h = 70 * c / max(counts.max(), 1.0)
        pen.rectangle([left + raw.edges[i] * side + 2, bar_top + 70 - h, left + raw.edges[i + 1] * side - 2,
                       bar_top + 70], fill=(190, 190, 210))  # fmt: skip
    pen.text((left, bar_top + 74), "cells per bin (T = 1)", fill=(0, 0, 0), font=font)
    for rel, colour in ((raw, (200, 40, 40)), (tuned, (30, 80, 200))):
        points = [xy(float(p), float(q)) for p, q in zip(rel.mean_predicted, rel.share_true, strict=True)
                  if np.isfinite(p) and np.isfinite(q)]  # fmt: skip
        if len(points) > 1:
            pen.line(points, fill=colour, width=2)
        for x, y in points:
            pen.ellipse([x - 4, y - 4, x + 4, y + 4], fill=colour)
    pen.text((left + side + 20, top + 10), f"T = 1: ECE {raw.ece:.3f}", fill=(200, 40, 40), font=font)
    pen.text((left + side + 20, top + 30), f"T = {temperature:.2f}: ECE {tuned.ece:.3f}", fill=(30, 80, 200),
             font=font)  # fmt: skip
    pen.text((left + side + 20, top + 50), "grey: perfect calibration", fill=(120, 120, 120), font=font)
    pen.text((left, 15), title, fill=(0, 0, 0), font=font)
    pen.text((left + side / 2 - 80, top + side + 20), "mean road probability of the samples", fill=(0, 0, 0),
             font=font)  # fmt: skip
    pen.text((5, top - 25), "share of true road", fill=(0, 0, 0), font=font)
    path.parent.mkdir(parents=True, exist_ok=True)
    image.save(path)


def main(quick: bool) -> None:
    plan = QUICK if quick else FULL
    store = "--store" in sys.argv and not quick
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="pwm-bench-calibration-") as tmp:
        root = Path(tmp)
        model_dir = _base_model(root)
        print(f"calibration: shipped base world model at {model_dir.name}; {plan.drives} drives per set of "
              f"{plan.duration_s:g} s, {plan.states_per_drive} states each, N = {plan.n}")  # fmt: skip
        print("fitting set:")
        fit = collect(model_dir, FIT_DRIVES[: plan.drives], plan, root)
        print("scoring set:")
        score = collect(model_dir, SCORE_DRIVES[: plan.drives], plan, root)
        temperature, raw, tuned = report(fit, score, plan)
    print(f"calibration: {time.perf_counter() - started:.0f} s in all")
    if not quick:
        title = (
            f"base world model, {len(score)} held-out states of {plan.drives} drives, N = {plan.n}, cells "
            f"unobserved within {NEAR_ROAD_M:g} m of the true road; T fitted on {len(fit)} other states"
        )
        draw(raw, tuned, temperature, title, FIGURE)
        print(f"  drew {FIGURE.relative_to(REPO)}")
    if store:
        from service.base_models import default_base_dir, store_base_calibration

        store_base_calibration(default_base_dir(), {
            "temperature": round(temperature, 4),
            "fitted_on": [f"{w}-{s}" for w, s in FIT_DRIVES[: plan.drives]],
            "samples": plan.n,
            "states": len(fit),
            "ece_before": round(raw.ece, 4),
            "ece_after": round(tuned.ece, 4),
            "scored_on": [f"{w}-{s}" for w, s in SCORE_DRIVES[: plan.drives]],
        })  # fmt: skip
        print(f"  stored temperature {temperature:.4f} with the shipped base world model")


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)
