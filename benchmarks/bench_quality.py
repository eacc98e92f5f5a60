"""World-model quality on simulated logs: the paper's Table 3 for the service's default training recipe
(``worldmodel.recipe.DEFAULT_RECIPE``: preset, BEV geometry, batch, learning rate, augmentation) plus two baselines
trained and evaluated the same way — "past only" (unseen cells as not-road) and a deterministic U-Net completion.

Data: logs from ``sim.log.simulate_log`` ingested by ``perception.ingest`` with the default ingestion config,
except poses from the log's ground truth (so the true world can be looked up around each sample); the last log of
each run is the validation log. Targets are ``x_full`` (no stage-1 pseudo ground truth in this benchmark). Scored
against ``x_full`` (the paper's protocol) and against the true world (``sim.truth``), which the paper could not do.
Every departure from the default recipe is printed in the "overrides" line.

Quick mode trains for a few minutes and only checks the pipeline; the acceptance figures come from the full run
(at most 30 minutes of CPU training). ``--sweep`` trains the recipe once per BEV geometry (extent x past/future
windows) for the same number of steps and prints one table (docs/recipe.md). ``--presets A,B`` trains the recipe
once per architecture preset for the same number of steps on the same logs and prints each one's held-out IoU
beside its training minutes, so presets compare by IoU per CPU-minute (docs/base-model.md).
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from torch import nn

from perception.geometry import SampleGeometry
from perception.grid import Channel
from worldmodel.metrics import EvalTable, Table3Accumulator
from worldmodel.model import WorldModel
from worldmodel.recipe import DEFAULT_RECIPE, StatePairAugment, TrainRecipe
from worldmodel.sources import ArrayBatchSource
from worldmodel.state import observed_mask, partial_input
from worldmodel.train import TrainBatch, TrainProgress, train_world_model

STYLES = ("grid", "suburban", "rural")
N = 32
# The benchmark's one ingestion override: poses from the log's ground truth, so the true world lines up.
ODOMETRY = "log"
SWEEP_EXTENTS_M = (48.0, 64.0, 80.0)
SWEEP_WINDOWS_M = ((10.0, 25.0), (20.0, 40.0))


@dataclass
class Split:
    past: NDArray[np.float32]
    full: NDArray[np.float32]
    truth: NDArray[np.float32]


def simulate_logs(folder: Path, n_logs: int, duration_s: float) -> list[Path]:
    from sim.log import SimConfig, simulate_log

    paths = []
    for k in range(n_logs):
        path = folder / f"log{k}.mcap"
        sim = SimConfig(seed=100 + k, world=STYLES[k % len(STYLES)], duration_s=duration_s, beams=16, columns=900)
        simulate_log(path, sim)
        paths.append(path)
    return paths


def ingest_dataset(paths: Sequence[Path], geometry: SampleGeometry) -> tuple[Split, Split]:
    """Ingest the logs with the default ingestion config at ``geometry``; all but the last are training data."""
    from perception.ingest import IngestConfig, ingest_log
    from sim.truth import read_truth

    config = IngestConfig(grid=geometry.grid, past_m=geometry.past_m, future_m=geometry.future_m, odometry=ODOMETRY)
    splits: list[list[tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]]] = [[], []]
    for k, path in enumerate(paths):
        truth = read_truth(path)
        assert truth is not None
        target = splits[1 if k == len(paths) - 1 else 0]
        for s in ingest_log(path, config):
            target.append((s.x_past, s.x_full, truth.true_road(s.meta.pose_xy_yaw, geometry.grid)))
    train, val = ([np.stack([t[i] for t in part]).astype(np.float32) for i in range(3)] for part in splits)
    return Split(*train), Split(*val)


class AugmentedSource:
    """Batches of an :class:`ArrayBatchSource` through the recipe's augmentation (what the service's replay source
    does), from a generator seeded per step so a run is reproducible."""

    def __init__(self, split: Split, augment: StatePairAugment | None, seed: int = 0) -> None:
        # Without augmentation, the paper's training-time 90° turns still apply.
        self.inner = ArrayBatchSource(split.past, split.full, seed=seed, rotate90=augment is None)
        self.augment = augment
        self.seed = seed

    def prepare(self, rank: int, world_size: int, start_step: int) -> None:
        self.inner.prepare(rank, world_size, start_step)

    def next_batch(self, batch_size: int) -> TrainBatch:
        step = self.inner.step
        batch = self.inner.next_batch(batch_size)
        if self.augment is None:
            return batch
        rng = np.random.default_rng([self.seed, step, 1])
        c = batch.x_past.shape[1]
        for i in range(len(batch.x_past)):
            both = self.augment(np.concatenate([batch.x_past[i], batch.x_target[i]]), rng)
            batch.x_past[i], batch.x_target[i] = both[:c], both[c:]
        return batch


class UNet(nn.Module):
    """A deterministic completion baseline: three down/up levels with skips, road logit out."""

    def __init__(self, width: int = 16) -> None:
        super().__init__()
        w = [width, 2 * width, 4 * width, 4 * width]

        def block(i: int, o: int) -> nn.Sequential:
            return nn.Sequential(nn.Conv2d(i, o, 3, padding=1), nn.GELU(), nn.Conv2d(o, o, 3, padding=1), nn.GELU())

        self.down = nn.ModuleList([block(3, w[0]), block(w[0], w[1]), block(w[1], w[2]), block(w[2], w[3])])
        self.up = nn.ModuleList([block(w[3] + w[2], w[2]), block(w[2] + w[1], w[1]), block(w[1] + w[0], w[0])])
        self.out = nn.Conv2d(w[0], 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for i, layer in enumerate(self.down):
            x = layer(x if i == 0 else F.avg_pool2d(x, 2))
            skips.append(x)
        for layer, skip in zip(self.up, reversed(skips[:-1]), strict=True):
            x = layer(torch.cat([F.interpolate(x, scale_factor=2.0, mode="nearest"), skip], dim=1))
        return self.out(x)[:, 0]


def train_unet(source: AugmentedSource, steps: int, batch: int, seed: int = 0) -> UNet:
    """Masked BCE on the cells observed in x_full, on the same batches (and augmentation) as the world model."""
    torch.manual_seed(seed)
    net = UNet()
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=0.01)
    source.prepare(0, 1, 0)
    for _ in range(steps):
        b = source.next_batch(batch)
        x = torch.from_numpy(partial_input(b.x_past))
        target = torch.from_numpy(np.ascontiguousarray(b.x_target[:, Channel.ROAD]))
        mask = torch.from_numpy(observed_mask(b.x_target).astype(np.float32))
        loss = (F.binary_cross_entropy_with_logits(net(x), target, reduction="none") * mask).sum() / mask.sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return net.eval()


def evaluate(predict: object, val: Split, deterministic: bool) -> EvalTable:
    acc = Table3Accumulator()
    for i in range(len(val.past)):
        samples = predict(val.past[i], i)  # type: ignore[operator]
        acc.add(samples, val.past[i], val.full[i], truth=val.truth[i], deterministic=deterministic)
    return acc.table()


def past_only(state: NDArray[np.float32], _: int) -> NDArray[np.float32]:
    road = np.where(state[Channel.OBSERVED] > 0.5, state[Channel.ROAD], 0.0)
    return road[None].astype(np.float32)


def _evenly(val: Split, limit: int) -> Split:
    if len(val.past) <= limit:
        return val
    keep = np.linspace(0, len(val.past) - 1, limit).round().astype(int)  # evenly spaced along the drive
    return Split(val.past[keep], val.full[keep], val.truth[keep])


def train_hvae(recipe: TrainRecipe, train: Split, out: Path, steps: int) -> tuple[WorldModel, float]:
    def report(p: TrainProgress) -> None:
        if p.step % max(1, steps // 5) == 0:
            print(f"  hvae step {p.step}/{p.steps}: loss {p.loss:.4f} ({p.steps_per_s:.2f} steps/s)", flush=True)

    config = recipe.train_config(steps=steps, checkpoint_every=0, device="cpu")
    result = train_world_model(AugmentedSource(train, recipe.augmenter()), config, out, on_progress=report)
    return WorldModel.load(out, device="cpu"), result.seconds


def main(quick: bool, likelihood: str | None = None, sweep: bool = False, presets: Sequence[str] = ()) -> None:
    n_logs, duration, steps, max_val = (3, 30.0, 200, 24) if quick else (7, 90.0, 1500, 200)
    recipe = DEFAULT_RECIPE.with_overrides(likelihood=likelihood)
    overrides = [f"steps {steps} (default {DEFAULT_RECIPE.steps})", f"odometry {ODOMETRY!r} (ground-truth poses)"]
    if recipe.likelihood != DEFAULT_RECIPE.likelihood:
        overrides.append(f"likelihood {recipe.likelihood}")
    print(f"recipe (the service default): {DEFAULT_RECIPE.describe()}")
    print(f"overrides: {'; '.join(overrides)}")
    if sweep:
        run_sweep(recipe, n_logs, duration, steps if not quick else 150, max_val)
        return
    if presets:
        run_presets(recipe, presets, n_logs, duration, steps, max_val)
        return
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        start = time.perf_counter()
        train, val = ingest_dataset(simulate_logs(folder, n_logs, duration), recipe.geometry)
        val = _evenly(val, max_val)
        print(
            f"data: {len(train.past)} train / {len(val.past)} val states ({n_logs} logs of {duration:.0f} s) in "
            f"{time.perf_counter() - start:.0f} s; unobserved-in-past share of x_full-observed cells "
            f"{np.mean((val.full[:, 2] > 0.5) & (val.past[:, 2] <= 0.5)) / np.mean(val.full[:, 2] > 0.5):.2f}"
        )
        model, hvae_s = train_hvae(recipe, train, folder / "hvae", steps)
        start = time.perf_counter()
        unet = train_unet(AugmentedSource(train, recipe.augmenter()), steps, recipe.batch_size)
        unet_s = time.perf_counter() - start
        print(
            f"training: hvae {steps} steps in {hvae_s:.0f} s, U-Net {steps} steps in {unet_s:.0f} s "
            f"(batch {recipe.batch_size})"
        )
        start = time.perf_counter()
        hvae_table = evaluate(lambda s, i: model.sample(s, N, seed=i), val, deterministic=False)
        eval_s = time.perf_counter() - start

        def unet_predict(state: NDArray[np.float32], _: int) -> NDArray[np.float32]:
            with torch.inference_mode():
                return torch.sigmoid(unet(torch.from_numpy(partial_input(state[None])))).numpy()

        unet_table = evaluate(unet_predict, val, deterministic=True)
        past_table = evaluate(past_only, val, deterministic=True)

    name = f"{recipe.preset} HVAE ({recipe.architecture().likelihood})"
    print(hvae_table.as_text(f"{name}, road IoU (%), N samples per state ({eval_s:.0f} s)"))
    print(unet_table.as_text("deterministic U-Net (same for every N)"))
    print(past_table.as_text("past only, unseen as not-road"))
    hv_mean = hvae_table.value("mean_unobserved", 1)
    hv_best8 = hvae_table.value("best_unobserved", 8)
    hv_mean32, hv_best32 = hvae_table.value("mean_unobserved", 32), hvae_table.value("best_unobserved", 32)
    past_unob = past_table.value("mean_unobserved", 1)
    unet_unob = unet_table.value("mean_unobserved", 1)

    def beats(a: float | None, b: float | None) -> str:
        return "beats" if a is not None and b is not None and a > b else "does not beat"

    spread = None if hv_best32 is None or hv_mean32 is None else hv_best32 - hv_mean32
    print(
        f"checks (unobserved cells): hvae mean-of-1 {_fmt(hv_mean)} vs past only {_fmt(past_unob)} -> "
        f"{beats(hv_mean, past_unob)}; hvae best-of-8 {_fmt(hv_best8)} vs U-Net {_fmt(unet_unob)} -> "
        f"{beats(hv_best8, unet_unob)}; best-of-32 minus mean-of-32 = {_fmt(spread)} points (target >= 1)"
    )


def run_sweep(recipe: TrainRecipe, n_logs: int, duration: float, steps: int, max_val: int) -> None:
    """The recipe at each geometry of the sweep, every one trained for ``steps`` steps on the same logs.

    Each geometry is scored on its own validation states (a larger square or window makes other states), so the
    table says which geometry the model learns best at equal compute, beside the "past only" baseline.
    """
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        paths = simulate_logs(folder, n_logs, duration)
        for extent in SWEEP_EXTENTS_M:
            for past_m, future_m in SWEEP_WINDOWS_M:
                geometry = replace(recipe.geometry, extent_m=extent, past_m=past_m, future_m=future_m)
                candidate = replace(recipe, geometry=geometry)
                train, val = ingest_dataset(paths, geometry)
                val = _evenly(val, max_val)
                print(f"geometry {geometry.describe()}: {len(train.past)} train / {len(val.past)} val states")
                torch.manual_seed(0)
                out = folder / f"hvae-{extent:g}-{past_m:g}-{future_m:g}"
                model, seconds = train_hvae(candidate, train, out, steps)
                table = evaluate(lambda s, i, m=model: m.sample(s, 8, seed=i), val, deterministic=False)
                past = evaluate(past_only, val, deterministic=True)
                rows.append((geometry, len(train.past), table, past, seconds))
    print(f"\nsweep: {recipe.preset}, {steps} steps each, batch {recipe.batch_size}, N = 8 samples per state")
    print(
        f"{'extent':>7} {'past':>5} {'future':>6} {'train':>6} {'mean8 unobs':>11} {'best8 unobs':>11} "
        f"{'mean8 all':>9} {'past-only unobs':>15} {'train s':>7}"
    )
    for g, n_train, table, past, seconds in rows:
        print(
            f"{g.extent_m:>6g}m {g.past_m:>4g}m {g.future_m:>5g}m {n_train:>6} "
            f"{_fmt(table.value('mean_unobserved', 8)):>11} {_fmt(table.value('best_unobserved', 8)):>11} "
            f"{_fmt(table.value('mean_all', 8)):>9} {_fmt(past.value('mean_unobserved', 1)):>15} {seconds:>7.0f}"
        )


def run_presets(
    recipe: TrainRecipe, presets: Sequence[str], n_logs: int, duration: float, steps: int, limit: int
) -> None:
    """Each preset trained ``steps`` steps on the same logs and batches, scored on the same validation states."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        train, val = ingest_dataset(simulate_logs(folder, n_logs, duration), recipe.geometry)
        val = _evenly(val, limit)
        print(f"presets: {len(train.past)} train / {len(val.past)} val states, {steps} steps each")
        past = evaluate(past_only, val, deterministic=True)
        for name in presets:
            torch.manual_seed(0)
            model, seconds = train_hvae(replace(recipe, preset=name), train, folder / f"hvae-{name}", steps)
            table = evaluate(lambda s, i, m=model: m.sample(s, 8, seed=i), val, deterministic=False)
            rows.append((name, table, seconds))
    print(f"{'preset':>12} {'mean8 unobs':>11} {'best8 unobs':>11} {'train min':>9} {'IoU per min':>11}")
    for name, table, seconds in rows:
        mean8 = table.value("mean_unobserved", 8)
        per_min = None if mean8 is None else mean8 / (seconds / 60.0)
        print(
            f"{name:>12} {_fmt(mean8):>11} {_fmt(table.value('best_unobserved', 8)):>11} {seconds / 60.0:>9.1f} "
            f"{_fmt(per_min):>11}"
        )
    print(f"{'past only':>12} {_fmt(past.value('mean_unobserved', 1)):>11}  (the baseline, same states)")


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


if __name__ == "__main__":
    import sys

    chosen = sys.argv[sys.argv.index("--likelihood") + 1] if "--likelihood" in sys.argv else None
    named = sys.argv[sys.argv.index("--presets") + 1].split(",") if "--presets" in sys.argv else []
    main(quick="--quick" in sys.argv, likelihood=chosen, sweep="--sweep" in sys.argv, presets=named)
