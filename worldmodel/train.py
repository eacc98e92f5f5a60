"""The training loop of the world model: AdamW with warm-up, EMA, gradient clipping and skipped updates,
seeded per-sample noise, exact resume from safetensors checkpoints, and DistributedDataParallel under torchrun.

Batches come from a :class:`BatchSource`; augmentation is the source's job (the service's replay source applies
``perception.augment`` and random 90° rotations), so this loop sees every batch exactly as given.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Protocol, runtime_checkable

import numpy as np
import torch
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field
from torch.nn.parallel import DistributedDataParallel

from perception.geometry import SampleGeometry
from worldmodel.checkpoint import CheckpointInfo, latest_checkpoint, read_checkpoint, write_checkpoint
from worldmodel.device import resolve_device
from worldmodel.distributed import DistContext, barrier, mean_across, setup_distributed
from worldmodel.ema import ema_rate, make_ema, update_ema
from worldmodel.errors import GeometryMismatchError, InvalidRequestError
from worldmodel.hvae import HierarchicalVAE
from worldmodel.noise import derive_seed, draw_noise
from worldmodel.presets import ModelConfig, get_preset
from worldmodel.state import observed_mask, partial_input, target_input
from worldmodel.train_start import TrainingState, rng_state, starting_state

log = logging.getLogger(__name__)


@dataclass
class TrainBatch:
    """One batch in probability space. ``x_past`` (B, C, H, W) with C = 6 or 3; ``x_target`` the same layout.

    ``target_mask`` (B, H, W) marks the target cells that carry loss: all cells when the target is x_star,
    the cells observed in x_full otherwise. None means "the target's observed channel" (all cells if it has
    fewer than three channels). ``weights`` (B,) scale each sample's loss (prioritized replay's importance
    weights); None weighs all samples 1.
    """

    ids: Sequence[int]
    x_past: NDArray[np.float32]
    x_target: NDArray[np.float32]
    target_mask: NDArray[np.bool_] | None = None
    weights: NDArray[np.float32] | None = None


@runtime_checkable
class BatchSource(Protocol):
    """Where training batches come from. Optional extras, used when present:

    ``prepare(rank, world_size, start_step)``: called once before the loop (so a resumed or distributed run
    can draw the batches an uninterrupted single run would); ``report_losses(ids, losses)``: per-sample losses
    after each step (prioritized replay).
    """

    def next_batch(self, batch_size: int) -> TrainBatch: ...


class TrainConfig(BaseModel):
    """Training hyper-parameters. ``steps`` is the run's total: a resumed run continues up to it.

    Build it from a recipe (``worldmodel.recipe.TrainRecipe.train_config``) rather than field by field; the
    defaults here are for tests and library use.
    """

    model_config = ConfigDict(extra="forbid")

    preset: str = "bev64-cpu"
    model: ModelConfig | None = Field(None, description="a custom architecture instead of the preset")
    steps: int = Field(300, ge=0)
    batch_size: int = Field(8, gt=0, description="per process")
    lr: float = Field(1.5e-4, gt=0)
    warmup_steps: int = Field(100, ge=0)
    weight_decay: float = Field(0.01, ge=0)
    beta1: float = Field(0.9, ge=0, lt=1)
    beta2: float = Field(0.9, ge=0, lt=1)
    ema_rate: float = Field(0.999, ge=0, lt=1)
    grad_clip: float | None = Field(None, gt=0, description="None: the preset's")
    skip_threshold: float | None = Field(None, gt=0, description="None: the preset's")
    match_weight: float = Field(1.0, ge=0, description="w in NLL + KL(q‖p) + w·KL(q‖q_ψ)")
    detach_oracle: bool = Field(False, description="stop KL(q‖q_ψ) gradients into the oracle (code: False)")
    seed: int = 0
    device: str = "auto"
    num_threads: int | None = Field(None, gt=0)
    checkpoint_every: int = Field(1000, ge=0, description="0: only at the end")
    log_every: int = Field(10, gt=0)
    loss_history: int = Field(10000, ge=0, description="losses kept in state.json")
    geometry: SampleGeometry | None = Field(
        None, description="what the training states cover; recorded in the checkpoint so users ingest to match"
    )
    # Throughput options, off by default: on a two-core AVX2 CPU none of them raised training samples/s
    # (benchmarks/bench_worldmodel.py prints the comparison, docs/measurements.md the figures); GPUs and CPUs with
    # AMX or AVX512-BF16 are where they pay.
    channels_last: bool = Field(False, description="weights and batches in channels-last memory format")
    compile: bool = Field(False, description="torch.compile the training forward pass (compile time is paid once)")
    precision: Literal["fp32", "bf16"] = Field(
        "fp32", description="bf16: autocast the forward pass to bfloat16 (weights and optimiser stay fp32)"
    )

    def architecture(self) -> ModelConfig:
        return self.model if self.model is not None else get_preset(self.preset)


@dataclass
class TrainProgress:
    """What ``on_progress`` receives every ``log_every`` steps and at the end (means over the processes)."""

    step: int
    steps: int
    loss: float
    nll: float
    kl_prior: float
    kl_match: float
    grad_norm: float
    lr: float
    skipped_updates: int
    steps_per_s: float
    elapsed_s: float


@dataclass
class TrainResult:
    """The outcome of one call: the last checkpoint, its version, and how the run went."""

    run_dir: Path
    checkpoint: Path | None
    version: str | None
    step: int
    steps_run: int
    skipped_updates: int
    final_loss: float | None
    seconds: float
    steps_per_s: float
    parent: str | None
    checkpoints: list[CheckpointInfo] = field(default_factory=list)


def _to_tensors(
    batch: TrainBatch, grid: int, device: torch.device, expected: int
) -> tuple[torch.Tensor, torch.Tensor, NDArray[np.float32]]:
    x_past = np.asarray(batch.x_past, dtype=np.float32)
    x_target = np.asarray(batch.x_target, dtype=np.float32)
    for name, arr in (("x_past", x_past), ("x_target", x_target)):
        if arr.ndim == 4 and arr.shape[2:] != (grid, grid):
            raise GeometryMismatchError(
                f"batch {name} holds {arr.shape[2]}x{arr.shape[3]}-cell states but the model takes {grid}x{grid}: "
                "the buffer was ingested with another perception.grid_size than the preset's"
            )
        if arr.ndim != 4 or arr.shape[0] != expected or arr.shape[2:] != (grid, grid) or arr.shape[1] < 2:
            raise InvalidRequestError(f"batch {name} has shape {arr.shape}; expected ({expected}, C, {grid}, {grid})")
        if not np.isfinite(arr).all():
            # One NaN input would poison the weights (and, under DDP, every rank's): refuse the batch instead.
            raise InvalidRequestError(f"batch {name} holds NaN or infinite values")
    if x_past.shape[1] < 3:
        raise InvalidRequestError("batch x_past needs road, intensity and observed channels")
    if len(batch.ids) != expected:
        raise InvalidRequestError(f"batch has {len(batch.ids)} ids for {expected} samples")
    if batch.target_mask is not None:
        mask = np.asarray(batch.target_mask, dtype=bool)
        if mask.shape != (expected, grid, grid):
            raise InvalidRequestError(f"batch target_mask has shape {mask.shape}")
    elif x_target.shape[1] >= 3:
        mask = observed_mask(x_target)
    else:
        mask = np.ones((expected, grid, grid), dtype=bool)
    part = torch.from_numpy(partial_input(x_past)).to(device)
    targ = torch.from_numpy(target_input(x_target, mask)).to(device)
    return part, targ, x_past


def _weighted_mean(per_sample: torch.Tensor, weights: NDArray[np.float32] | None, device: torch.device) -> torch.Tensor:
    """The batch loss: the mean of per-sample losses, each scaled by its importance weight when given."""
    if weights is None:
        return per_sample.mean()
    w = np.asarray(weights, dtype=np.float32)
    if w.shape != tuple(per_sample.shape) or not np.isfinite(w).all() or (w < 0).any():
        raise InvalidRequestError(f"batch weights must be {tuple(per_sample.shape)} finite non-negative values")
    return (per_sample * torch.from_numpy(w).to(device)).mean()


@dataclass
class _StepOutcome:
    """One step's mean (loss, nll, kl_prior, kl_match), the loss over all processes and the terms over this
    one's samples, with the step's gradient norm and learning rate."""

    means: tuple[float, float, float, float]
    grad_norm: float
    lr: float


@dataclass
class _Run:
    """What one call trains with, fixed before its first step, and the :class:`TrainingState` the steps move on."""

    config: TrainConfig
    arch: ModelConfig
    ctx: DistContext
    device: torch.device
    out_dir: Path
    model: HierarchicalVAE
    ema: torch.nn.Module
    optimizer: torch.optim.Optimizer
    trained: torch.nn.Module  # the model as the steps call it: wrapped by DDP and torch.compile when asked
    state: TrainingState
    on_checkpoint: Callable[[CheckpointInfo], None] | None
    checkpoints: list[CheckpointInfo] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.layout = torch.channels_last if self.config.channels_last else torch.contiguous_format
        self.grad_clip = self.config.grad_clip if self.config.grad_clip is not None else self.arch.grad_clip
        self.skip_threshold = (
            self.config.skip_threshold if self.config.skip_threshold is not None else self.arch.skip_threshold
        )
        self.latent_shapes = self.model.latent_shapes()
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        self.train_dump = self.config.model_dump(mode="json")

    def save(self) -> None:
        """Checkpoint the current step on rank 0 (then tell ``on_checkpoint``); every rank waits for it."""
        if self.ctx.is_main:
            state, history = self.state, self.config.loss_history
            info = write_checkpoint(
                self.out_dir,
                step=state.step,
                model_config=self.arch,
                train_config=self.train_dump,
                model_state=self.model.state_dict(),
                ema_state=self.ema.state_dict(),
                optimizer=self.optimizer,
                state={
                    "skipped_updates": state.skipped,
                    "updates": state.updates,
                    "losses": state.losses[-history:] if history else [],
                    "rng": rng_state(),
                    "parent": state.parent,
                    "world_size": self.ctx.world_size,
                    "seed": self.config.seed,
                },
            )
            self.checkpoints.append(info)
            if self.on_checkpoint is not None:
                self.on_checkpoint(info)
        barrier(self.ctx)


@dataclass
class _ProgressWindow:
    """The step means since the last report, averaged into a :class:`TrainProgress` every ``log_every`` steps
    and at the last step. ``on_progress`` is None on the ranks that do not report."""

    config: TrainConfig
    first_step: int
    last_step: int
    on_progress: Callable[[TrainProgress], None] | None
    loop_start: float = field(default_factory=time.perf_counter)
    window: list[tuple[float, float, float, float]] = field(default_factory=list)

    def record(self, outcome: _StepOutcome, state: TrainingState) -> None:
        self.window.append(outcome.means)
        step = state.step
        if self.on_progress is None or not (step % self.config.log_every == 0 or step == self.last_step):
            return
        elapsed = time.perf_counter() - self.loop_start
        means = np.mean(np.array(self.window), axis=0)
        self.on_progress(
            TrainProgress(
                step=step,
                steps=self.config.steps,
                loss=float(means[0]),
                nll=float(means[1]),
                kl_prior=float(means[2]),
                kl_match=float(means[3]),
                grad_norm=outcome.grad_norm,
                lr=outcome.lr,
                skipped_updates=state.skipped,
                steps_per_s=(step - self.first_step) / elapsed if elapsed > 0 else 0.0,
                elapsed_s=elapsed,
            )
        )
        self.window = []


def _build_model(
    config: TrainConfig, arch: ModelConfig, device: torch.device, ctx: DistContext
) -> tuple[HierarchicalVAE, torch.nn.Module, torch.optim.Optimizer]:
    """The fresh model, its EMA copy and the AdamW optimiser."""
    torch.manual_seed(config.seed)  # identical initial weights on every rank
    model = HierarchicalVAE(arch).to(device)
    ema = make_ema(model)
    if ctx.is_main:
        n_params = sum(p.numel() for p in model.parameters())
        log.info("world model %s: %.2f M parameters on %s", arch.name, n_params / 1e6, device)
    optimizer = torch.optim.AdamW(
        model.parameters(),
        lr=config.lr,
        betas=(config.beta1, config.beta2),
        weight_decay=config.weight_decay,
    )
    return model, ema, optimizer


def _training_module(
    model: HierarchicalVAE, config: TrainConfig, ctx: DistContext, device: torch.device
) -> torch.nn.Module:
    """The model in the memory format asked for, wrapped for DDP under torchrun and compiled when asked."""
    if config.channels_last:
        model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # untyped overload
    if config.precision == "bf16" and device.type == "cpu" and not torch.ops.mkldnn._is_mkldnn_bf16_supported():
        log.warning("bf16 autocast on a CPU without native bf16 support (AVX512-BF16 or AMX) is emulated and slow")
    trained: torch.nn.Module = model
    if ctx.distributed:
        trained = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    if config.compile:
        trained = torch.compile(trained)  # type: ignore[assignment]
    return trained


def _learning_rate(config: TrainConfig, step: int) -> float:
    """Linear warm-up over ``warmup_steps``, then constant; a function of the run's step, so resumes agree."""
    return config.lr * min(1.0, (step + 1) / config.warmup_steps) if config.warmup_steps else config.lr


def _apply_update(run: _Run, loss: torch.Tensor) -> float:
    """Back-propagate, clip, and step the optimiser and EMA unless the gradient norm says skip; the norm."""
    state, optimizer = run.state, run.optimizer
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = float(torch.nn.utils.clip_grad_norm_(run.params, run.grad_clip))
    # Every rank sees the same all-reduced gradients, so every rank takes the same decision here.
    if not math.isfinite(grad_norm) or grad_norm >= run.skip_threshold:
        state.skipped += 1
        optimizer.zero_grad(set_to_none=True)
        log.warning("step %d: skipped update (grad norm %.4g)", state.step, grad_norm)
    else:
        optimizer.step()
        update_ema(run.ema, run.model, ema_rate(run.config.ema_rate, state.updates))
        state.updates += 1
    return grad_norm


def _train_step(run: _Run, source: BatchSource) -> _StepOutcome:
    """One step at ``run.state.step``: the batch, its per-sample noise, the forward pass, the update, the losses."""
    config, state, device = run.config, run.state, run.device
    lr = _learning_rate(config, state.step)
    for group in run.optimizer.param_groups:
        group["lr"] = lr
    batch = source.next_batch(config.batch_size)
    x_part, x_targ, _ = _to_tensors(batch, run.arch.grid_size, device, config.batch_size)
    x_part, x_targ = x_part.contiguous(memory_format=run.layout), x_targ.contiguous(memory_format=run.layout)
    offset = run.ctx.rank * config.batch_size
    seeds = [derive_seed(config.seed, state.step, offset + i) for i in range(config.batch_size)]
    noise = draw_noise(seeds, run.latent_shapes, device)
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=config.precision == "bf16"):
        terms = run.trained(x_part, x_targ, noise.latents, config.match_weight, config.detach_oracle)
    grad_norm = _apply_update(run, _weighted_mean(terms.loss.float(), batch.weights, device))
    per_sample = terms.loss.detach().float().cpu().numpy().astype(float)
    report = getattr(source, "report_losses", None)
    if callable(report):
        report(list(batch.ids), per_sample.tolist())
    step_loss = mean_across(run.ctx, float(per_sample.mean()), device)
    state.losses.append(step_loss)
    state.step += 1
    means = (
        step_loss,
        float(terms.nll.detach().mean()),
        float(terms.kl_prior.detach().mean()),
        float(terms.kl_match.detach().mean()),
    )
    return _StepOutcome(means, grad_norm, lr)


def _final_checkpoint(run: _Run, resume_from: Path | None, first_step: int) -> None:
    """Checkpoint the step the call ended at; a resume with nothing left to train names the checkpoint it found."""
    if run.state.step > first_step or (resume_from is None and run.config.steps == 0):
        run.save()
    elif resume_from is not None and run.ctx.is_main:
        run.checkpoints.append(CheckpointInfo(resume_from, read_checkpoint(resume_from).version, run.state.step))


def _result(run: _Run, started: float, loop_start: float, first_step: int) -> TrainResult:
    seconds = time.perf_counter() - started
    loop_seconds = time.perf_counter() - loop_start
    state, last = run.state, run.checkpoints[-1] if run.checkpoints else None
    steps_run = state.step - first_step
    return TrainResult(
        run_dir=run.out_dir,
        checkpoint=last.path if last else None,
        version=last.version if last else None,
        step=state.step,
        steps_run=steps_run,
        skipped_updates=state.skipped,
        final_loss=float(np.mean(state.losses[-10:])) if state.losses else None,
        seconds=seconds,
        steps_per_s=steps_run / loop_seconds if loop_seconds > 0 and steps_run > 0 else 0.0,
        parent=state.parent,
        checkpoints=run.checkpoints,
    )


def train_world_model(
    source: BatchSource,
    config: TrainConfig,
    out_dir: Path,
    resume: bool = False,
    init_from: Path | None = None,
    on_progress: Callable[[TrainProgress], None] | None = None,
    on_checkpoint: Callable[[CheckpointInfo], None] | None = None,
    stop_at: int | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> TrainResult:
    """Train up to ``config.steps`` total steps, writing checkpoints into the run folder ``out_dir``.

    ``stop_at`` ends this call early, with a checkpoint, at that step: the learning-rate schedule is still the
    whole run's, so a run trained in pieces (resumed after each) equals one uninterrupted run.
    ``should_stop``, asked after every step, does the same on demand: once it says True the call checkpoints and
    returns at that step (a round's job giving way to a queued upload). It must answer alike on every rank.

    ``resume`` continues from ``out_dir``'s latest checkpoint (weights, EMA, optimizer, step, RNG, counters);
    without one it starts fresh. ``init_from`` (a checkpoint or run folder) starts weights and EMA from a
    parent's EMA weights for fine-tuning, with a fresh optimizer. ``on_checkpoint`` is called on rank 0 after
    each checkpoint is in place (the service registers it).
    """
    started = time.perf_counter()
    ctx: DistContext = setup_distributed()
    device = resolve_device(config.device, ctx.local_rank)
    if config.num_threads is not None:
        torch.set_num_threads(config.num_threads)
    arch = config.architecture()
    out_dir = Path(out_dir)

    resume_from = latest_checkpoint(out_dir) if resume else None
    model, ema, optimizer = _build_model(config, arch, device, ctx)
    state = starting_state(resume_from, init_from, arch, model, ema, optimizer, device)
    trained = _training_module(model, config, ctx, device)
    prepare = getattr(source, "prepare", None)
    if callable(prepare):
        prepare(ctx.rank, ctx.world_size, state.step)
    run = _Run(config, arch, ctx, device, out_dir, model, ema, optimizer, trained, state, on_checkpoint)

    first_step = state.step
    last_step = config.steps if stop_at is None else min(config.steps, stop_at)
    progress = _ProgressWindow(config, first_step, last_step, on_progress if ctx.is_main else None)
    model.train()
    while state.step < last_step:
        progress.record(_train_step(run, source), state)
        if should_stop is not None and state.step < last_step and should_stop():
            break  # the final checkpoint below is the one a resume continues from
        if config.checkpoint_every and state.step % config.checkpoint_every == 0 and state.step < last_step:
            run.save()
    _final_checkpoint(run, resume_from, first_step)
    return _result(run, started, progress.loop_start, first_step)
