"""Stage-1 pseudo ground truth on simulated logs, where the true world is known.

Simulated drives (``sim.log.simulate_log``) are ingested (``perception.ingest``, log poses so the true state of
each sample lines up with ``World.true_state``); stage 1 is trained on the samples of some worlds and fills the
samples of another. Printed:
- road IoU of x_star against the true world on the cells x_full never observed, against two baselines: unseen
  taken as not road (what a model trained on x_full learns), and a morphological closing of x_full's road;
- intensity statistics (mean, std, fraction of marking-bright cells) of the inpainted road against observed road;
- regeneration throughput through a real replay buffer (SQLite), against the model-only fill rate (anchor);
- full mode only: the world model (``bev64-cpu``) trained on x_star against the same model trained on x_full, both
  scored against the true world.

``PWM_BENCH_SEED`` (default 0) seeds stage 1: its results swing with the seed, so compare several.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from perception.grid import Channel, GridSpec
from perception.sample import BevSample
from worldmodel.pseudo_gt import PseudoGroundTruth, Stage1Batch, Stage1Config, train_stage1
from worldmodel.pseudo_gt.config import StructureConfig, TextureConfig, TrainConfig

log = logging.getLogger(__name__)

MARKING_BRIGHT = 0.45  # between asphalt (about 0.22) and paint (about 0.72) in sim.labels.REFLECTIVITY
NOISE_PLANES = 4
CLOSING_RADII = (2, 4, 6, 8, 12)  # cells; the best one on the test set is reported (favours the baseline)


@dataclass(frozen=True)
class BenchPlan:
    grid: GridSpec
    past_m: float
    future_m: float
    stride_m: float
    duration_s: float
    train_worlds: tuple[tuple[str, int], ...]
    test_worlds: tuple[tuple[str, int], ...]
    stage1: Stage1Config
    world_model_steps: int  # 0 skips the world-model comparison


def _plan(quick: bool) -> BenchPlan:
    # 2 m cells over 128 m: the lidar sees the near roads whole, so the holes worth filling (crossing streets
    # behind buildings, roads beyond range) only appear on a grid wider than the sensor's clear view.
    grid = GridSpec(64, 128.0)
    # Measured here: without skips and at the paper's lr 2e-4 the structure loss stayed at the prior's
    # entropy (0.45) after 200 steps; with skips and lr 1e-3 it reached 0.18 (0.14 after 300 steps, x_star
    # IoU 0.30 against 0.12 for the best closing). CPU budgets need the latter.
    structure = StructureConfig(grid_size=64, base_width=8, max_width=64, skips=True)
    # Context-encoder holes: measured here, they lift the inpainted marking-bright fraction from 0.001 to
    # 0.10 (observed road 0.16) within the same step budget.
    # Noise planes let the generator paint samples rather than the conditional mean (std 0.36x -> about 1x of
    # observed road); holes at 0.6 rather than 1.0 kept it from over-painting markings (bright 3.4x -> 1.8x).
    texture = TextureConfig(
        grid_size=64, gen_width=8, disc_width=8, max_width=64, hole_weight=0.6, noise_channels=NOISE_PLANES
    )
    # The generator's average serves, and of its snapshots the one nearest observed road on the holdout: one GAN
    # run alone drifted 0.67x-1.52x around the target statistics (see worldmodel/pseudo_gt/selection.py).
    fast = TrainConfig(
        structure_lr=1e-3,
        texture_lr=5e-4,
        structure_batch=16,
        texture_batch=8,
        seed=int(os.environ.get("PWM_BENCH_SEED", "0")),
        texture_ema=0.99,
        texture_select_every=50,
    )
    if quick:
        stage1 = Stage1Config(structure, texture, replace(fast, structure_steps=250, texture_steps=100))
        return BenchPlan(
            grid, 40.0, 40.0, 3.0, 25.0, (("grid", 1), ("suburban", 2), ("rural", 3)), (("grid", 11),), stage1, 0
        )
    # 1500 structure steps, not 600: measured on this plan's data, x_star / best closing went from 1.19x to 2.83x
    # (seed 0) and from 0.41x to 0.87x (seed 1). The seed spread is that large at this budget, so three structure
    # candidates train and the holdout keeps one. Measured on 7 single runs, about half were weak (x_star IoU
    # 0.09-0.14 against 0.29-0.48), and the holdout score told them apart (>= 0.16 against <= 0.11).
    stage1 = Stage1Config(
        structure, texture, replace(fast, structure_steps=1500, texture_steps=800, structure_restarts=3)
    )
    return BenchPlan(
        grid,
        40.0,
        40.0,
        2.0,
        30.0,
        (("grid", 1), ("suburban", 2), ("rural", 3), ("grid", 4), ("suburban", 5)),
        (("grid", 11), ("suburban", 12)),
        stage1,
        400,
    )


@dataclass
class Samples:
    x_past: NDArray[np.float32]  # (N, 6, H, W)
    x_full: NDArray[np.float32]
    truth: NDArray[np.float32]  # World.true_state at each sample's pose
    originals: list[BevSample]


def simulate(folder: Path, worlds: tuple[tuple[str, int], ...], plan: BenchPlan) -> Samples:
    from perception.ingest import IngestConfig, ingest_log
    from sim.log import SimConfig, simulate_log
    from sim.world import generate_world

    pasts, fulls, truths, originals = [], [], [], []
    for style, seed in worlds:
        path = folder / f"{style}-{seed}.mcap"
        simulate_log(path, SimConfig(world=style, seed=seed, duration_s=plan.duration_s))
        world = generate_world(style, seed)
        config = IngestConfig(
            grid=plan.grid,
            past_m=plan.past_m,
            future_m=plan.future_m,
            memory_m=plan.past_m,
            stride_m=plan.stride_m,
            odometry="log",  # truth-aligned poses: the benchmark scores stage 1, not the odometry
        )
        with ingest_log(path, config) as run:
            for sample in run:
                pasts.append(sample.x_past)
                fulls.append(sample.x_full)
                truths.append(world.true_state(sample.meta.pose_xy_yaw, plan.grid))
                originals.append(sample)
        print(f"  {style}-{seed}: {run.report.samples} samples, {run.report.path_length_m:.0f} m", flush=True)
    if not pasts:
        raise RuntimeError("the simulated logs gave no samples; lengthen duration_s")
    return Samples(np.stack(pasts), np.stack(fulls), np.stack(truths), originals)


class ArraySource:
    """Stage-1 training pairs drawn uniformly from arrays."""

    def __init__(self, samples: Samples, seed: int = 0) -> None:
        self.samples = samples
        self.rng = np.random.default_rng(seed)

    def next_batch(self, batch_size: int) -> Stage1Batch:
        idx = self.rng.integers(0, len(self.samples.x_full), batch_size)
        return Stage1Batch(self.samples.x_past[idx], self.samples.x_full[idx])


def iou(pred: NDArray[np.bool_], truth: NDArray[np.bool_], where: NDArray[np.bool_]) -> float:
    inter = np.count_nonzero(pred & truth & where)
    union = np.count_nonzero((pred | truth) & where)
    return inter / union if union else float("nan")


def closing_baseline(x_full: NDArray[np.float32], radius: int) -> NDArray[np.bool_]:
    """x_full's observed road (> 0.5), morphologically closed with a disc of ``radius`` cells."""
    yy, xx = np.mgrid[-radius : radius + 1, -radius : radius + 1]
    disc = xx**2 + yy**2 <= radius**2
    road = (x_full[:, Channel.ROAD] > 0.5) & (x_full[:, Channel.OBSERVED] > 0.5)
    # Pad so roads running off the grid are not eroded at the border; no closing across samples.
    return np.stack([ndimage.binary_closing(r, structure=disc, border_value=0, iterations=1) for r in road])


def intensity_stats(values: NDArray[np.float32]) -> tuple[float, float, float]:
    if values.size == 0:
        return float("nan"), float("nan"), float("nan")
    return float(values.mean()), float(values.std()), float(np.mean(values > MARKING_BRIGHT))


def _within(a: float, b: float, tolerance: float = 0.2) -> str:
    if not (np.isfinite(a) and np.isfinite(b)) or b == 0:
        return "n/a"
    return f"{a / b:.2f}x {'ok' if abs(a / b - 1) <= tolerance else 'OUTSIDE 20 %'}"


def structure_report(test: Samples, x_star: NDArray[np.float32]) -> None:
    truth = test.truth[:, Channel.ROAD] > 0.5
    unobserved = test.x_full[:, Channel.OBSERVED] <= 0.5
    star = x_star[:, Channel.ROAD] > 0.5
    unseen_as_not_road = np.zeros_like(truth)
    closings = {r: iou(closing_baseline(test.x_full, r), truth, unobserved) for r in CLOSING_RADII}
    best_r = max(closings, key=lambda r: closings[r] if np.isfinite(closings[r]) else -1.0)
    ours = iou(star, truth, unobserved)
    print(f"  cells unobserved in x_full: {unobserved.mean():.1%}; true road there: {truth[unobserved].mean():.1%}")
    print("  road IoU on cells unobserved in x_full (vs true world):")
    print(f"    x_star (stage 1)          {ours:.3f}")
    print(f"    unseen as not road        {iou(unseen_as_not_road, truth, unobserved):.3f}")
    for r, value in closings.items():
        print(f"    closing, disc r={r:<2d}        {value:.3f}")
    print(f"  ratio x_star / best closing (r={best_r}): {ours / closings[best_r]:.2f}x")
    observed = ~unobserved
    print(f"  road IoU on observed cells (sanity, x_star keeps them): {iou(star, truth, observed):.3f}")


def texture_report(test: Samples, x_star: NDArray[np.float32]) -> None:
    observed = test.x_full[:, Channel.OBSERVED] > 0.5
    observed_road = observed & (test.x_full[:, Channel.ROAD] > 0.75)
    inpainted = ~observed & (x_star[:, Channel.ROAD] > 0.5)
    real = intensity_stats(test.x_full[:, Channel.INTENSITY][observed_road])
    fake = intensity_stats(x_star[:, Channel.INTENSITY][inpainted])
    truth = intensity_stats(test.truth[:, Channel.INTENSITY][inpainted & (test.truth[:, Channel.ROAD] > 0.5)])
    print(f"  intensity on road ({observed_road.sum()} observed cells, {inpainted.sum()} inpainted cells):")
    print("    statistic        observed   inpainted  ratio            (true world there)")
    for name, a, b, c in zip(("mean", "std", "bright frac"), fake, real, truth, strict=True):
        print(f"    {name:<15s}  {b:8.3f}   {a:8.3f}   {_within(a, b):<15s}  {c:.3f}")


def regeneration_report(folder: Path, test: Samples, model: PseudoGroundTruth) -> None:
    from replay.buffer import BufferConfig, ReplayBuffer
    from service.pseudo_gt import regenerate_buffer

    start = time.perf_counter()
    model.fill(test.x_full)
    fill_rate = len(test.x_full) / (time.perf_counter() - start)

    buffer = ReplayBuffer(f"sqlite:///{folder / 'bench.db'}", folder / "blobs", BufferConfig(val_fraction=0.0))
    try:
        record = buffer.register_log("cd" * 32, "bench.mcap", 1)
        buffer.add(record.id, test.originals)
        report = regenerate_buffer(buffer, model, "all")
        stale = regenerate_buffer(buffer, model, "stale")
    finally:
        close = getattr(buffer, "close", None)
        if callable(close):
            close()
    print(f"  model-only fill (anchor): {fill_rate:.1f} samples/s")
    print(
        f"  regeneration through the buffer: {report.samples_per_s:.1f} samples/s "
        f"({report.processed} written, {len(report.skipped)} skipped), {report.samples_per_s / fill_rate:.2f}x anchor"
    )
    print(f"  second pass (stale): {stale.candidates} candidates, {stale.processed} written")


def world_model_report(
    folder: Path, train: Samples, train_star: NDArray[np.float32], test: Samples, steps: int
) -> None:
    """Same world model, same steps, trained on x_full vs on x_star; road IoU of its samples vs the truth."""
    import torch

    from worldmodel.model import WorldModel
    from worldmodel.train import TrainBatch, TrainConfig, train_world_model

    class Targets:
        def __init__(self, target: NDArray[np.float32]) -> None:
            self.target = target
            self.rng = np.random.default_rng(0)

        def next_batch(self, batch_size: int) -> TrainBatch:
            idx = self.rng.integers(0, len(self.target), batch_size)
            return TrainBatch(idx.tolist(), train.x_past[idx], self.target[idx])

    truth = test.truth[:, Channel.ROAD] > 0.5
    unobserved = test.x_past[:, Channel.OBSERVED] <= 0.5
    print(f"  world model (bev64-cpu, {steps} steps) vs the true world on cells unseen in x_past (4 samples each):")
    for name, target in (("trained on x_full", train.x_full), ("trained on x_star", train_star)):
        out = folder / name.replace(" ", "-")
        torch.manual_seed(0)
        # bev64-cpu, not tiny: measured, tiny never crossed 0.5 on unseen cells after 1000 steps in either arm
        # (IoU 0.000 for both), which compares nothing.
        config = TrainConfig(
            preset="bev64-cpu", steps=steps, batch_size=8, lr=2e-3, warmup_steps=20, device="cpu", checkpoint_every=0
        )
        result = train_world_model(Targets(target), config, out)
        if result.checkpoint is None:
            raise RuntimeError(f"world-model training ({name}) wrote no checkpoint")
        model = WorldModel.load(result.checkpoint, device="cpu")
        scores, bce = [], []
        for i, state in enumerate(test.x_past):
            road = model.sample(state, 4, seed=i)[:, 0]
            scores.append(np.mean([iou(p > 0.5, truth[i], unobserved[i]) for p in road]))
            # Threshold-free as well: a weakly trained model may never cross 0.5.
            p = np.clip(road.mean(0)[unobserved[i]], 1e-4, 1 - 1e-4)
            t = truth[i][unobserved[i]]
            bce.append(float(-np.mean(t * np.log(p) + (1 - t) * np.log(1 - p))) if t.size else np.nan)
        print(f"    {name:<20s} IoU {np.nanmean(scores):.3f}   BCE of mean road probability {np.nanmean(bce):.3f}")


def main(quick: bool) -> None:
    plan = _plan(quick)
    with tempfile.TemporaryDirectory(prefix="bench-pseudo-gt-") as tmp:
        folder = Path(tmp)
        start = time.perf_counter()
        print("simulating and ingesting (train worlds, then test worlds)", flush=True)
        train = simulate(folder, plan.train_worlds, plan)
        test = simulate(folder, plan.test_worlds, plan)
        print(f"  {len(train.x_full)} train / {len(test.x_full)} test samples in {time.perf_counter() - start:.0f} s")
        aligned = iou(
            train.x_full[:, Channel.ROAD] > 0.75,
            train.truth[:, Channel.ROAD] > 0.5,
            train.x_full[:, Channel.OBSERVED] > 0.5,
        )
        print(f"  sanity: observed road IoU of x_full vs the true world {aligned:.3f}")

        start = time.perf_counter()
        seed = plan.stage1.train.seed
        # The holdout that scores the structure candidates: other draws of the training worlds (the service
        # uses its validation split). The test worlds stay unseen.
        result = train_stage1(
            ArraySource(train, seed), plan.stage1, folder / "stage1", holdout=ArraySource(train, seed + 1)
        )
        state = json.loads((result.path / "state.json").read_text())
        print(
            f"stage 1 trained (seed {seed}): {result.structure_steps} structure steps x "
            f"{plan.stage1.train.structure_restarts} candidates + {result.texture_steps} texture steps in "
            f"{result.seconds:.0f} s, structure loss {result.structure_loss:.3f}, texture mse {result.texture_mse:.4f}"
        )
        scores = ", ".join(f"{v:.4f}" for v in state["structure_candidate_scores"])
        print(
            f"  structure candidates' holdout losses [{scores}]: "
            f"kept seed {state['structure_seed']}, mode {result.mode}"
        )
        if state.get("texture_snapshot"):
            snap = state["texture_snapshot"]
            print(f"  texture snapshot of step {snap['step']} serves (holdout distance {snap['distance']:.4f})")
        model = PseudoGroundTruth.load(result.path)
        x_star = model.fill(test.x_full)
        structure_report(test, x_star)
        texture_report(test, x_star)
        regeneration_report(folder, test, model)
        if plan.world_model_steps:
            world_model_report(folder, train, model.fill(train.x_full), test, plan.world_model_steps)
