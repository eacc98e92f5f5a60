"""World-model quality on simulated logs: the paper's Table 3 for ``bev64-cpu`` plus two baselines trained and
evaluated the same way — "past only" (unseen cells as not-road) and a deterministic U-Net completion.

Data: logs from ``sim.log.simulate_log`` ingested by ``perception.ingest`` (poses from the log's ground truth, so
the true world can be looked up around each sample); the last log of each run is the validation log. Targets are
``x_full`` (no stage-1 pseudo ground truth in this benchmark). Scored against ``x_full`` (the paper's protocol) and
against the true world (``sim.truth``), which the paper could not do.

Quick mode trains for a few minutes and only checks the pipeline; the acceptance figures come from the full run
(at most 30 minutes of CPU training).
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from torch import nn

from perception.grid import Channel, GridSpec
from worldmodel.metrics import EvalTable, Table3Accumulator
from worldmodel.model import WorldModel
from worldmodel.presets import PRESETS
from worldmodel.sources import ArrayBatchSource
from worldmodel.state import observed_mask, partial_input
from worldmodel.train import TrainConfig, TrainProgress, train_world_model

GRID = GridSpec(64, 48.0)
STYLES = ("grid", "suburban", "rural")
N = 32


@dataclass
class Split:
    past: NDArray[np.float32]
    full: NDArray[np.float32]
    truth: NDArray[np.float32]


def simulate_dataset(folder: Path, n_logs: int, duration_s: float) -> tuple[Split, Split]:
    """Simulate and ingest ``n_logs`` logs; all but the last are training data."""
    from perception.ingest import IngestConfig, ingest_log
    from sim.log import SimConfig, simulate_log
    from sim.truth import read_truth

    config = IngestConfig(grid=GRID, past_m=10.0, future_m=25.0, memory_m=60.0, stride_m=2.0, odometry="log")
    splits: list[list[tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]]] = [[], []]
    for k in range(n_logs):
        path = folder / f"log{k}.mcap"
        sim = SimConfig(seed=100 + k, world=STYLES[k % len(STYLES)], duration_s=duration_s, beams=16, columns=900)
        simulate_log(path, sim)
        truth = read_truth(path)
        assert truth is not None
        target = splits[1 if k == n_logs - 1 else 0]
        for s in ingest_log(path, config):
            target.append((s.x_past, s.x_full, truth.true_road(s.meta.pose_xy_yaw, GRID)))
    train, val = ([np.stack([t[i] for t in part]).astype(np.float32) for i in range(3)] for part in splits)
    return Split(*train), Split(*val)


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


def train_unet(train: Split, steps: int, batch: int, seed: int = 0) -> UNet:
    """Masked BCE on the cells observed in x_full, same batches (and 90° rotations) as the world model."""
    torch.manual_seed(seed)
    net = UNet()
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=0.01)
    source = ArrayBatchSource(train.past, train.full, seed=seed, rotate90=True)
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


def main(quick: bool, likelihood: str = "bernoulli-logistic") -> None:
    n_logs, duration, steps, max_val = (3, 30.0, 200, 24) if quick else (7, 90.0, 1500, 200)
    batch = 8
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        start = time.perf_counter()
        train, val = simulate_dataset(folder, n_logs, duration)
        if len(val.past) > max_val:  # evenly spaced along the validation drive
            keep = np.linspace(0, len(val.past) - 1, max_val).round().astype(int)
            val = Split(val.past[keep], val.full[keep], val.truth[keep])
        print(
            f"data: {len(train.past)} train / {len(val.past)} val states ({n_logs} logs of {duration:.0f} s) in "
            f"{time.perf_counter() - start:.0f} s; unobserved-in-past share of x_full-observed cells "
            f"{np.mean((val.full[:, 2] > 0.5) & (val.past[:, 2] <= 0.5)) / np.mean(val.full[:, 2] > 0.5):.2f}"
        )

        def report(p: TrainProgress) -> None:
            if p.step % max(1, steps // 5) == 0:
                print(f"  hvae step {p.step}/{p.steps}: loss {p.loss:.4f} ({p.steps_per_s:.2f} steps/s)", flush=True)

        arch = PRESETS["bev64-cpu"].model_copy(update={"likelihood": likelihood})
        config = TrainConfig(
            model=arch,
            steps=steps,
            batch_size=batch,
            lr=2e-3,  # measured here: mean IoU 85 % after 200 steps at 2e-3; at 3e-4 the loss barely moves in 60
            warmup_steps=20,
            checkpoint_every=0,
            log_every=10,
        )
        source = ArrayBatchSource(train.past, train.full, seed=0, rotate90=True)
        result = train_world_model(source, config, folder / "hvae", on_progress=report)
        hvae_s = result.seconds
        start = time.perf_counter()
        unet = train_unet(train, steps, batch)
        unet_s = time.perf_counter() - start
        print(f"training: hvae {steps} steps in {hvae_s:.0f} s, U-Net {steps} steps in {unet_s:.0f} s (batch {batch})")

        model = WorldModel.load(folder / "hvae", device="cpu")
        start = time.perf_counter()
        hvae_table = evaluate(lambda s, i: model.sample(s, N, seed=i), val, deterministic=False)
        eval_s = time.perf_counter() - start

        def unet_predict(state: NDArray[np.float32], _: int) -> NDArray[np.float32]:
            with torch.inference_mode():
                return torch.sigmoid(unet(torch.from_numpy(partial_input(state[None])))).numpy()

        unet_table = evaluate(unet_predict, val, deterministic=True)
        past_table = evaluate(past_only, val, deterministic=True)

    print(hvae_table.as_text(f"bev64-cpu HVAE ({likelihood}), road IoU (%), N samples per state ({eval_s:.0f} s)"))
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


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


if __name__ == "__main__":
    import sys

    chosen = sys.argv[sys.argv.index("--likelihood") + 1] if "--likelihood" in sys.argv else "bernoulli-logistic"
    main(quick="--quick" in sys.argv, likelihood=chosen)
