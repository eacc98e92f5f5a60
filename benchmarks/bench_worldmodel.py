"""World-model speed: samples/s for N = 32, achieved FLOP/s against the fp32 GEMM rate measured in the same run,
batched sampling against a batch-1 loop, and training steps/s.

Weights are freshly initialised: speed does not depend on their values. FLOPs are counted by
``torch.utils.flop_counter`` on the real forward passes (convolutions and matrix products, 2 FLOPs per MAC).
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from worldmodel.device import resolve_device
from worldmodel.hvae import HierarchicalVAE
from worldmodel.model import WorldModel
from worldmodel.presets import PRESETS
from worldmodel.sources import ArrayBatchSource
from worldmodel.state import partial_input
from worldmodel.train import TrainConfig, train_world_model

N = 32


def _best_time(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm-up (allocations, kernel selection)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def gemm_rate(size: int, repeats: int, device: torch.device) -> float:
    """fp32 GEMM FLOP/s on this machine and thread setting: the anchor the model's rate is judged against."""
    a = torch.randn(size, size, device=device)
    b = torch.randn(size, size, device=device)

    def run() -> None:
        torch.mm(a, b)
        if device.type == "cuda":
            torch.cuda.synchronize()

    return 2.0 * size**3 / _best_time(run, repeats)


def _state(grid: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    state = np.zeros((6, grid, grid), np.float32)
    rows, cols = np.mgrid[0:grid, 0:grid]
    seen = (rows - grid / 2) ** 2 + (cols - grid / 2) ** 2 <= (0.25 * grid) ** 2
    road = np.abs(cols - grid / 2) < grid / 16
    state[0] = np.where(seen, np.where(road, 0.9, 0.1), 0.5)
    state[1] = np.where(seen & road, rng.uniform(0.2, 0.4, (grid, grid)), 0.0)
    state[2] = seen
    return state


def sampling_flops(model: WorldModel, state: np.ndarray, n: int) -> float:
    """FLOPs of one ``sample(state, n)`` call: one encoder pass plus n decoder passes."""
    counter = FlopCounterMode(display=False)
    with counter:
        model.sample(state, n, seed=0)
    return float(counter.get_total_flops())


def bench_sampling(preset: str, device: torch.device, repeats: int, gemm: float) -> None:
    torch.manual_seed(0)
    model = WorldModel(HierarchicalVAE(PRESETS[preset]), f"{preset}-bench", device)
    state = _state(model.grid_size)
    n = min(N, model.max_samples)
    flops = sampling_flops(model, state, n)
    batched = _best_time(lambda: model.sample(state, n, seed=1), repeats)

    def loop() -> None:
        for j in range(n):
            model.sample(state, 1, seed=j)

    single = _best_time(loop, max(1, repeats // 2))
    rate = flops / batched
    print(
        f"{preset:>12}: N={n}: {n / batched:8.1f} samples/s ({1e3 * batched / n:.2f} ms/sample), "
        f"{flops / n / 1e9:.3f} GFLOP/sample, {rate / 1e9:.1f} GFLOP/s = {rate / gemm:.2f} of fp32 GEMM; "
        f"batch-1 loop {n / single:.1f} samples/s -> batched/loop = {single / batched:.2f}x"
    )


def bench_training(preset: str, device: torch.device, steps: int, batch: int) -> None:
    config = PRESETS[preset]
    g = config.grid_size
    state = _state(g)
    past = np.stack([np.rot90(state, k, axes=(1, 2)) for k in range(4)]).astype(np.float32)
    full = past.copy()
    full[:, 2] = 1.0
    full[:, 0] = np.where(full[:, 0] == 0.5, 0.1, full[:, 0])
    source = ArrayBatchSource(past, full, seed=0)
    cfg = TrainConfig(
        preset=preset, steps=steps, batch_size=batch, warmup_steps=1, checkpoint_every=0, device=str(device)
    )
    with tempfile.TemporaryDirectory() as tmp:
        result = train_world_model(source, cfg, Path(tmp))
    # FLOPs of one training step's forward pass; backward is about twice that.
    net = HierarchicalVAE(config).to(device)
    x = torch.from_numpy(partial_input(past[:1].repeat(batch, axis=0))).to(device)
    eps = [torch.randn(batch, *s, device=device) for s in net.latent_shapes()]
    counter = FlopCounterMode(display=False)
    with counter:
        net(x, x, eps).loss.mean().backward()
    step_flops = float(counter.get_total_flops())
    print(
        f"{preset:>12}: training batch {batch}: {result.steps_per_s:.2f} steps/s "
        f"({result.steps_per_s * batch:.1f} samples/s, {step_flops / 1e9:.1f} GFLOP/step, "
        f"{step_flops * result.steps_per_s / 1e9:.1f} GFLOP/s)"
    )


def main(quick: bool) -> None:
    device = resolve_device("auto")
    print(f"device {device}, torch threads {torch.get_num_threads()}")
    gemm = gemm_rate(1024 if quick else 2048, 3 if quick else 10, device)
    print(f"anchor: fp32 GEMM {gemm / 1e9:.1f} GFLOP/s")
    presets = ["bev64-cpu"] if quick else ["tiny", "bev64-cpu", "bev128"]
    if device.type == "cuda":
        presets.append("bev256-paper")
    for preset in presets:
        bench_sampling(preset, device, 2 if quick else 5, gemm)
    bench_training("bev64-cpu", device, 6 if quick else 30, 8)


if __name__ == "__main__":
    import sys

    main(quick="--quick" in sys.argv)
