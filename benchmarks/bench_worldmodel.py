"""World-model speed: samples/s for N = 32, achieved FLOP/s against the fp32 GEMM rate measured in the same run,
batched sampling against a batch-1 loop, and training throughput.

Training: the real training loop (``train_world_model``) on the same number of samples per run for each
throughput option the CPU can run (channels-last, a doubled batch at half the steps, bf16 autocast where the CPU
has native bf16, ``torch.compile`` with ``--compile``), interleaved with the GEMM anchor; steps/s, samples/s,
GFLOP/s as a share of GEMM and the ratio against today's fp32 batch-8 run. ``--training`` runs only that.

Sampling runs on each inference backend (``worldmodel.inference``: PyTorch and the ONNX Runtime graph, after its
parity check against PyTorch), in the same interleaved rounds, and ``POST /v1/sample`` end to end against one
``pwm serve`` per backend. ``--activations`` instead times GELU against its tanh approximation and SiLU;
``--presets`` puts the CPU presets (``bev64-cpu`` and ``bev64-s2d``, its space-to-depth variant) side by side,
sampling and fp32 training.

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

import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

from service.threads import child_environment
from worldmodel.device import resolve_device
from worldmodel.hvae import HierarchicalVAE
from worldmodel.inference import BACKENDS
from worldmodel.model import CPU_GROUP_BYTES, WorldModel
from worldmodel.onnx_runtime import (
    PARITY_ATOL,
    PARITY_OUTLIER_FRACTION,
    ExportError,
    OnnxWorldModel,
    ParityError,
    export_graphs,
)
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


def runtime_model(model: WorldModel) -> OnnxWorldModel | None:
    """``model`` on the ONNX Runtime backend (same thread count as torch), with its export time and parity check
    printed; None (and why) when it cannot be exported."""
    started = time.perf_counter()
    try:
        onnx_model = OnnxWorldModel.from_model(model, num_threads=torch.get_num_threads(), check=False)
        built = time.perf_counter() - started
        outliers, largest = onnx_model.check_parity(n=4)
    except (ExportError, ParityError) as exc:
        print(f"{model.preset:>12} onnxruntime: unavailable, PyTorch serves: {exc}")
        return None
    print(
        f"{model.preset:>12} onnxruntime: export and compile {built:.1f} s; parity with PyTorch for the same noise: "
        f"largest difference {largest:.2g}, {outliers:.2%} of values beyond {PARITY_ATOL:g} "
        f"(allowed {PARITY_OUTLIER_FRACTION:.2%})"
    )
    return onnx_model


def bench_sampling(preset: str, device: torch.device, repeats: int, anchor: Gemm) -> None:
    torch.manual_seed(0)
    model = WorldModel(HierarchicalVAE(PRESETS[preset]), f"{preset}-bench", device)
    state = _state(model.grid_size)
    n = min(N, model.max_samples)
    flops = sampling_flops(model, state, n)  # the exported graph runs the same convolutions
    backends: dict[str, WorldModel] = {"pytorch": model}
    onnx_model = runtime_model(model)
    if onnx_model is not None:
        backends["onnxruntime"] = onnx_model

    def loop(m: WorldModel) -> Callable[[], object]:
        def run() -> None:
            for j in range(n):
                m.sample(state, 1, seed=j)

        return run

    def batched(m: WorldModel) -> Callable[[], object]:
        return lambda: m.sample(state, n, seed=1)

    # The anchor runs in the same rounds, so the FLOP share compares rates seen under the same conditions. A loop
    # comes right after it: a call straight after a GEMM looked up to ~10 % slower (caches, AVX-512 clocks),
    # which the loop spreads over its n calls and the single batched call would take whole.
    fns = [f for m in backends.values() for f in (loop(m), batched(m))]
    times = _best_times_interleaved([*fns, anchor], repeats)
    gemm = anchor.flops / times[-1]
    for i, (name, m) in enumerate(backends.items()):
        single, batch = times[2 * i], times[2 * i + 1]
        rate = flops / batch
        if isinstance(m, OnnxWorldModel):
            budget = f"{m.chunk} samples per run"
        else:
            budget = "none" if m.group_bytes is None else f"{m.group_bytes / MIB:g} MiB"
        print(
            f"{preset:>12} {name:<11}: N={n}: {n / batch:8.1f} samples/s ({1e3 * batch / n:.2f} ms/sample), "
            f"{flops / n / 1e9:.3f} GFLOP/sample, {rate / 1e9:.1f} GFLOP/s = {rate / gemm:.2f} of fp32 GEMM; "
            f"batch-1 loop {n / single:.1f} samples/s -> batched/loop = {single / batch:.2f}x (groups: {budget}; "
            f"GEMM in the same rounds {gemm / 1e9:.1f} GFLOP/s)"
        )
    if onnx_model is not None:
        torch_loop, onnx_batched = times[0], times[3]
        print(
            f"{'':>12}  onnxruntime N={n} against the PyTorch batch-1 loop: {torch_loop / onnx_batched:.2f}x, "
            f"against PyTorch N={n}: {times[1] / onnx_batched:.2f}x"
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


def bench_parity(preset: str) -> None:
    """Export and parity check alone, for a preset too big to time here (``bev256-paper`` on a CPU)."""
    torch.manual_seed(0)
    runtime_model(WorldModel(HierarchicalVAE(PRESETS[preset]), f"{preset}-bench", torch.device("cpu")))


def bench_api_backends(preset: str, reps: int) -> None:
    """``POST /v1/sample`` (N = 32, binary in and out) end to end against one ``pwm serve`` per backend, side by
    side on one registry, the requests alternating between them so both see the same machine load."""
    import httpx

    from api.npy import encode_npy
    from benchmarks.bench_api import serve_process
    from service.registry import WORLD_MODEL
    from service.runtime import open_runtime
    from service.settings import load_settings

    with tempfile.TemporaryDirectory(prefix="pwm-bench-backends-") as tmp, ExitStack() as stack:
        root = Path(tmp)
        past = _state(PRESETS[preset].grid_size)[None]
        cfg = TrainConfig(preset=preset, steps=1, batch_size=1, warmup_steps=1, checkpoint_every=0, device="cpu")
        result = train_world_model(ArrayBatchSource(past, past, seed=0), cfg, root / "model")
        assert result.checkpoint is not None and result.version is not None
        settings = load_settings(data_dir=root / "var")
        with open_runtime(settings, with_buffer=False) as rt:
            rt.registry.register(WORLD_MODEL, result.version, result.checkpoint, preset)
        clients: dict[str, httpx.Client] = {}
        for backend in BACKENDS:
            with child_environment({"PWM_INFERENCE__BACKEND": backend}):  # read when the server process starts
                url, _ = stack.enter_context(serve_process(root / "var"))
            clients[backend] = stack.enter_context(httpx.Client(base_url=url, timeout=120))
            served = clients[backend].get("/v1/models/current").json()["served"]
            if served.get("backend") != backend:
                print(f"{preset:>12} API: the {backend} server samples with {served.get('backend')}: {served}")
        body = encode_npy(_state(PRESETS[preset].grid_size)[:3].astype(np.float16))
        headers = {"Content-Type": "application/x-npy", "Accept": "application/x-npy"}
        times: dict[str, list[float]] = {backend: [] for backend in clients}
        for i in range(reps + 1):
            for backend, client in clients.items():
                started = time.perf_counter()
                client.post("/v1/sample", params={"n": N, "seed": 1}, content=body, headers=headers).raise_for_status()
                if i > 0:  # the first round warms up
                    times[backend].append(1e3 * (time.perf_counter() - started))
    medians = {backend: statistics.median(values) for backend, values in times.items()}
    print(
        f"{preset:>12} API end to end, POST /v1/sample N={N} binary, median of {reps}: "
        + ", ".join(f"{backend} {ms:.1f} ms" for backend, ms in medians.items())
        + (f" ({medians['pytorch'] / medians['onnxruntime']:.2f}x)" if len(medians) == 2 else "")
    )


_GELU = F.gelu  # the original: the replacements below must not call a replacement
ACTIVATIONS: dict[str, Callable[..., torch.Tensor]] = {
    "gelu-exact": _GELU,
    "gelu-tanh": lambda x: _GELU(x, approximate="tanh"),
    "silu": F.silu,
}


@contextmanager
def _activation(fn: Callable[..., torch.Tensor]) -> Iterator[None]:
    """Every ``F.gelu`` of the network replaced by ``fn`` (measurement only: the models are trained with GELU)."""
    torch.nn.functional.gelu = fn  # type: ignore[assignment]
    try:
        yield
    finally:
        torch.nn.functional.gelu = _GELU


def bench_activations(preset: str, repeats: int, anchor: Gemm) -> None:
    """Sampling speed per activation on both backends (an activation the runtime fuses may run faster); the
    activation is swapped in untrained networks, so this says nothing of quality."""
    torch.manual_seed(0)
    model = WorldModel(HierarchicalVAE(PRESETS[preset]), f"{preset}-bench", torch.device("cpu"))
    state = _state(model.grid_size)
    n = min(N, model.max_samples)
    for name, fn in ACTIVATIONS.items():
        with _activation(fn):
            onnx_model = OnnxWorldModel(model, *export_graphs(model.network), num_threads=torch.get_num_threads())
            torch_s, onnx_s, gemm_s = _best_times_interleaved(
                [lambda: model.sample(state, n, seed=1), lambda m=onnx_model: m.sample(state, n, seed=1), anchor],
                repeats,
            )
        flops = sampling_flops(model, state, n)
        gemm = anchor.flops / gemm_s
        print(
            f"{preset:>12} activation {name:<10}: N={n}: pytorch {n / torch_s:6.1f} samples/s "
            f"({flops / torch_s / gemm:.2f} of GEMM), onnxruntime {n / onnx_s:6.1f} samples/s "
            f"({flops / onnx_s / gemm:.2f} of GEMM)"
        )


@dataclass(frozen=True)
class TrainVariant:
    """One way of running the same training: the batch and ``TrainConfig``'s throughput options."""

    name: str
    batch: int
    options: dict[str, object]


def training_variants(device: torch.device, batch: int, with_compile: bool) -> list[TrainVariant]:
    """The baseline first, then each option the issue asked about that this machine can run."""
    variants = [
        TrainVariant("fp32 (today)", batch, {}),
        TrainVariant("channels-last", batch, {"channels_last": True}),
        TrainVariant(f"batch {2 * batch}", 2 * batch, {}),
        TrainVariant(f"batch {2 * batch}, channels-last", 2 * batch, {"channels_last": True}),
    ]
    if device.type == "cuda" or torch.ops.mkldnn._is_mkldnn_bf16_supported():
        variants.append(TrainVariant("bf16 autocast", batch, {"precision": "bf16"}))
    else:
        print(f"{'':>12}  bf16 autocast: not timed, this CPU has neither AVX512-BF16 nor AMX (it would be emulated)")
    if with_compile:
        variants.append(TrainVariant("torch.compile", batch, {"compile": True}))
    return variants


def _training_source(preset: str) -> ArrayBatchSource:
    state = _state(PRESETS[preset].grid_size)
    past = np.stack([np.rot90(state, k, axes=(1, 2)) for k in range(4)]).astype(np.float32)
    full = past.copy()
    full[:, 2] = 1.0
    full[:, 0] = np.where(full[:, 0] == 0.5, 0.1, full[:, 0])
    return ArrayBatchSource(past, full, seed=0)


def training_step_flops(preset: str, device: torch.device, batch: int) -> float:
    """FLOPs of one training step, forward and backward, counted by torch."""
    net = HierarchicalVAE(PRESETS[preset]).to(device)
    past = _training_source(preset).x_past
    x = torch.from_numpy(partial_input(past[:1].repeat(batch, axis=0))).to(device)
    eps = [torch.randn(batch, *s, device=device) for s in net.latent_shapes()]
    counter = FlopCounterMode(display=False)
    with counter:
        net(x, x, eps).loss.mean().backward()
    return float(counter.get_total_flops())


def bench_training(
    preset: str,
    device: torch.device,
    samples: int,
    batch: int,
    rounds: int,
    anchor: Gemm,
    baseline_only: bool = False,
) -> None:
    """Every variant trains on the same number of samples (fewer steps at a larger batch) through the real
    training loop, in interleaved rounds with the GEMM anchor (this box drifts); medians are printed. A run's
    wall time includes building the model and, for torch.compile, compiling it. ``baseline_only``: fp32 alone."""
    variants = training_variants(device, batch, with_compile="--compile" in sys.argv)
    if baseline_only:
        variants = variants[:1]
    flops = {v.batch: training_step_flops(preset, device, v.batch) for v in variants}
    loop_rate: dict[str, list[float]] = {v.name: [] for v in variants}
    wall: dict[str, list[float]] = {v.name: [] for v in variants}
    gemm_rates: list[float] = []
    for _ in range(rounds):
        gemm_rates.append(anchor.flops / _best_time(anchor, 3))
        for v in variants:
            cfg = TrainConfig(
                preset=preset,
                steps=max(1, samples // v.batch),
                batch_size=v.batch,
                warmup_steps=1,
                checkpoint_every=0,
                device=str(device),
                **v.options,  # type: ignore[arg-type]
            )
            with tempfile.TemporaryDirectory() as tmp:
                started = time.perf_counter()
                result = train_world_model(_training_source(preset), cfg, Path(tmp))
                wall[v.name].append(time.perf_counter() - started)
            loop_rate[v.name].append(result.steps_per_s)
    gemm = float(np.median(gemm_rates))
    base = variants[0]
    base_samples = float(np.median(loop_rate[base.name])) * base.batch
    print(
        f"{preset:>12}: training, {samples} samples per run, {rounds} interleaved rounds; fp32 GEMM {gemm / 1e9:.1f}"
        f" GFLOP/s; {flops[base.batch] / 1e9:.1f} GFLOP per step at batch {base.batch}"
    )
    for v in variants:
        steps_s = float(np.median(loop_rate[v.name]))
        rate = steps_s * flops[v.batch]
        print(
            f"{'':>12}  {v.name:<28} {steps_s:6.3f} steps/s {steps_s * v.batch:6.2f} samples/s  "
            f"{rate / 1e9:5.1f} GFLOP/s = {rate / gemm:.3f} of GEMM  samples/s {steps_s * v.batch / base_samples:.2f}x"
            f" of today  run {float(np.median(wall[v.name])):5.1f} s wall"
        )


def main(quick: bool) -> None:
    device = resolve_device("auto")
    print(f"device {device}, torch threads {torch.get_num_threads()}")
    anchor = Gemm(1024 if quick else 2048, device)
    print(f"anchor: fp32 GEMM {anchor.flops / _best_time(anchor, 3 if quick else 10) / 1e9:.1f} GFLOP/s")
    presets = ["bev64-cpu"] if quick else ["tiny", "bev64-cpu", "bev128"]
    if device.type == "cuda":
        presets.append("bev256-paper")
    if "--activations" in sys.argv:
        bench_activations("bev64-cpu", 3 if quick else 5, anchor)
        return
    if "--presets" in sys.argv:  # the CPU presets side by side: training and sampling as shares of fp32 GEMM
        for preset in ("bev64-cpu", "bev64-s2d"):
            bench_sampling(preset, device, 3 if quick else 5, anchor)
            bench_training(preset, device, 48 if quick else 160, 8, 2 if quick else 3, anchor, baseline_only=True)
        return
    if "--training" in sys.argv:  # the training comparison alone (add --compile to include torch.compile)
        bench_training("bev64-cpu", device, 48 if quick else 240, 8, 2 if quick else 3, anchor)
        return
    for preset in presets:
        bench_sampling(preset, device, 3 if quick else 5, anchor)
    if device.type == "cpu" and not quick:
        bench_parity("bev256-paper")  # too slow to time here; its parity is checked all the same
    bench_api_backends("bev64-cpu", 5 if quick else 20)
    bench_training("bev64-cpu", device, 48 if quick else 240, 8, 2 if quick else 3, anchor)


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)
