"""World-model speed: samples/s for N = 32, achieved FLOP/s against the fp32 GEMM rate measured in the same run,
batched sampling against a batch-1 loop, and training steps/s.

Weights are freshly initialised: speed does not depend on their values. FLOPs are counted by
``torch.utils.flop_counter`` on the real forward passes (convolutions and matrix products, 2 FLOPs per MAC).

On the CPU two diagnostics say where the time goes. A profile of one batched call splits its time into
convolutions (with their own FLOP rate against the GEMM anchor), the noise draws, and the element-wise rest. The
counted FLOPs are all convolution FLOPs, so the whole call's share of fp32 GEMM is the convolutions' own share
times their fraction of the time: it cannot exceed the convolutions' own share however fast the rest becomes.
And a sweep of the sample-group budget (``WorldModel.group_bytes``; the CPU default was chosen from it) runs the
budgets in interleaved rounds, so a drift of the machine's speed hits every budget alike.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

from worldmodel.device import resolve_device
from worldmodel.hvae import HierarchicalVAE
from worldmodel.model import CPU_GROUP_BYTES, WorldModel
from worldmodel.presets import PRESETS
from worldmodel.sources import ArrayBatchSource
from worldmodel.state import partial_input
from worldmodel.train import TrainConfig, train_world_model

N = 32
MIB = 1024 * 1024
GROUP_BUDGETS: list[int | None] = [None, 1 * MIB, 2 * MIB, 4 * MIB, 8 * MIB, 16 * MIB]


def _best_time(fn: Callable[[], object], repeats: int) -> float:
    return _best_times_interleaved([fn], repeats)[0]


def _best_times_interleaved(fns: list[Callable[[], object]], rounds: int) -> list[float]:
    """Best seconds of each function over ``rounds`` rounds that run them in turn.

    A ratio of two timings is only as good as the conditions they share: this box's speed drifts by tens of
    per cent within a minute, and timing one function to the end before the other let the batched/loop ratio of
    one commit read 2.05x and 4.46x in two runs.
    """
    for fn in fns:
        fn()  # warm-up
    best = [float("inf")] * len(fns)
    for _ in range(rounds):
        for i, fn in enumerate(fns):
            start = time.perf_counter()
            fn()
            best[i] = min(best[i], time.perf_counter() - start)
    return best


class Gemm:
    """An fp32 matrix product of two size² matrices: the anchor the model's FLOP rate is judged against."""

    def __init__(self, size: int, device: torch.device) -> None:
        self.a = torch.randn(size, size, device=device)
        self.b = torch.randn(size, size, device=device)
        self.flops = 2.0 * size**3
        self.device = device

    def __call__(self) -> None:
        torch.mm(self.a, self.b)
        if self.device.type == "cuda":
            torch.cuda.synchronize()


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


def time_by_kind(model: WorldModel, state: np.ndarray, n: int) -> dict[str, float]:
    """Seconds of one ``sample(state, n)`` call by operation kind: convolution, noise draw, everything else."""
    model.sample(state, n, seed=1)  # warm-up outside the profile
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        model.sample(state, n, seed=1)
    kinds = {"convolution": 0.0, "noise": 0.0, "other": 0.0}
    for event in prof.key_averages():
        seconds = event.self_cpu_time_total / 1e6
        if "convolution" in event.key:
            kinds["convolution"] += seconds
        elif event.key in ("aten::normal_", "aten::randn", "aten::uniform_", "aten::rand"):
            kinds["noise"] += seconds
        else:
            kinds["other"] += seconds
    return kinds


def sweep_group_budgets(model: WorldModel, state: np.ndarray, n: int, rounds: int) -> dict[int | None, float]:
    """Best seconds of ``sample(state, n)`` per group budget, the budgets interleaved round by round."""
    default = model.group_bytes

    def with_budget(budget: int | None) -> Callable[[], object]:
        def run() -> object:
            model.group_bytes = budget
            return model.sample(state, n, seed=1)

        return run

    times = _best_times_interleaved([with_budget(b) for b in GROUP_BUDGETS], rounds)
    model.group_bytes = default
    return dict(zip(GROUP_BUDGETS, times, strict=True))


def bench_sampling(preset: str, device: torch.device, repeats: int, anchor: Gemm) -> None:
    torch.manual_seed(0)
    model = WorldModel(HierarchicalVAE(PRESETS[preset]), f"{preset}-bench", device)
    state = _state(model.grid_size)
    n = min(N, model.max_samples)
    flops = sampling_flops(model, state, n)

    def loop() -> None:
        for j in range(n):
            model.sample(state, 1, seed=j)

    # The anchor runs in the same rounds, so the FLOP share compares rates seen under the same conditions. The
    # loop comes right after it: a call straight after a GEMM looked up to ~10 % slower (caches, AVX-512 clocks),
    # which the loop spreads over its n calls and the single batched call would take whole.
    single, batched, gemm_s = _best_times_interleaved([loop, lambda: model.sample(state, n, seed=1), anchor], repeats)
    gemm = anchor.flops / gemm_s
    rate = flops / batched
    budget = "none" if model.group_bytes is None else f"{model.group_bytes / MIB:g} MiB"
    print(
        f"{preset:>12}: N={n}: {n / batched:8.1f} samples/s ({1e3 * batched / n:.2f} ms/sample), "
        f"{flops / n / 1e9:.3f} GFLOP/sample, {rate / 1e9:.1f} GFLOP/s = {rate / gemm:.2f} of fp32 GEMM; "
        f"batch-1 loop {n / single:.1f} samples/s -> batched/loop = {single / batched:.2f}x (groups: {budget}; "
        f"GEMM in the same rounds {gemm / 1e9:.1f} GFLOP/s)"
    )
    if device.type != "cpu":
        return
    kinds = time_by_kind(model, state, n)
    total = sum(kinds.values())
    conv_rate = flops / kinds["convolution"]
    print(
        f"{'':>12}  time by kind: "
        + ", ".join(f"{k} {100 * v / total:.0f} %" for k, v in kinds.items())
        + f"; convolutions alone run at {conv_rate / 1e9:.1f} GFLOP/s = {conv_rate / gemm:.2f} of fp32 GEMM"
    )
    sweep = sweep_group_budgets(model, state, n, repeats)
    print(
        f"{'':>12}  group budget sweep (samples/s): "
        + ", ".join(f"{'none' if b is None else f'{b / MIB:g} MiB'} {n / t:.1f}" for b, t in sweep.items())
        + f" (default {CPU_GROUP_BYTES / MIB:g} MiB)"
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
    anchor = Gemm(1024 if quick else 2048, device)
    print(f"anchor: fp32 GEMM {anchor.flops / _best_time(anchor, 3 if quick else 10) / 1e9:.1f} GFLOP/s")
    presets = ["bev64-cpu"] if quick else ["tiny", "bev64-cpu", "bev128"]
    if device.type == "cuda":
        presets.append("bev256-paper")
    for preset in presets:
        bench_sampling(preset, device, 3 if quick else 5, anchor)
    bench_training("bev64-cpu", device, 6 if quick else 30, 8)


if __name__ == "__main__":
    import sys

    main(quick="--quick" in sys.argv)
