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
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
import torch
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field
from torch.nn.parallel import DistributedDataParallel

from perception.geometry import SampleGeometry
from worldmodel.checkpoint import (
    CheckpointInfo,
    latest_checkpoint,
    load_optimizer_meta,
    load_tensors,
    optimizer_from_tensors,
    read_checkpoint,
    write_checkpoint,
)
from worldmodel.device import resolve_device
from worldmodel.distributed import DistContext, barrier, mean_across, setup_distributed
from worldmodel.ema import ema_rate, make_ema, update_ema
from worldmodel.errors import CheckpointError, GeometryMismatchError, InvalidRequestError
from worldmodel.hvae import HierarchicalVAE
from worldmodel.noise import derive_seed, draw_noise
from worldmodel.presets import ModelConfig, get_preset
from worldmodel.state import observed_mask, partial_input, target_input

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


def _unwrap(model: torch.nn.Module) -> HierarchicalVAE:
    inner = model.module if isinstance(model, DistributedDataParallel) else model
    assert isinstance(inner, HierarchicalVAE)
    return inner


def _rng_state() -> dict[str, Any]:
    state: dict[str, Any] = {"torch_cpu": torch.get_rng_state().tolist()}
    if torch.cuda.is_available():
        state["torch_cuda"] = [s.tolist() for s in torch.cuda.get_rng_state_all()]
    return state


def _restore_rng(state: dict[str, Any]) -> None:
    if "torch_cpu" in state:
        torch.set_rng_state(torch.tensor(state["torch_cpu"], dtype=torch.uint8))
    if "torch_cuda" in state and torch.cuda.is_available():
        cuda = [torch.tensor(s, dtype=torch.uint8) for s in state["torch_cuda"]]
        if len(cuda) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(cuda)


def _load_weights(model: torch.nn.Module, tensors: dict[str, torch.Tensor], where: Path) -> None:
    try:
        model.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"weights in {where} do not fit the model: {str(exc).splitlines()[0]}") from None


def _check_same_architecture(config: ModelConfig, other: ModelConfig, where: Path) -> None:
    mine = config.model_dump(exclude={"max_samples", "sample_chunk", "grad_clip", "skip_threshold"})
    theirs = other.model_dump(exclude={"max_samples", "sample_chunk", "grad_clip", "skip_threshold"})
    if mine != theirs:
        differing = sorted(k for k in mine if mine[k] != theirs.get(k))
        raise CheckpointError(f"checkpoint {where} has a different architecture ({', '.join(differing)} differ)")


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
    grad_clip = config.grad_clip if config.grad_clip is not None else arch.grad_clip
    skip_threshold = config.skip_threshold if config.skip_threshold is not None else arch.skip_threshold
    out_dir = Path(out_dir)

    resume_from = latest_checkpoint(out_dir) if resume else None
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
    step, skipped, updates = 0, 0, 0
    losses: list[float] = []
    parent: str | None = None
    if resume_from is not None:
        loaded = read_checkpoint(resume_from)
        _check_same_architecture(arch, loaded.model, loaded.path)
        _load_weights(model, load_tensors(loaded.path, "model.safetensors", device), loaded.path)
        _load_weights(ema, load_tensors(loaded.path, "ema.safetensors", device), loaded.path)
        opt_state = optimizer_from_tensors(
            load_tensors(loaded.path, "optimizer.safetensors", device), load_optimizer_meta(loaded.path)
        )
        try:
            optimizer.load_state_dict(opt_state)
        except (ValueError, KeyError, RuntimeError) as exc:
            raise CheckpointError(f"optimizer state in {loaded.path} does not fit: {exc}") from None
        step = loaded.step
        skipped = int(loaded.state.get("skipped_updates", 0))
        updates = int(loaded.state.get("updates", step - skipped))
        losses = [float(x) for x in loaded.state.get("losses", [])]
        parent = loaded.state.get("parent")
        _restore_rng(loaded.state.get("rng", {}))
        log.info("resuming %s at step %d", loaded.path, step)
    elif init_from is not None:
        loaded = read_checkpoint(Path(init_from))
        _check_same_architecture(arch, loaded.model, loaded.path)
        parent_weights = load_tensors(loaded.path, "ema.safetensors", device)
        _load_weights(model, parent_weights, loaded.path)
        _load_weights(ema, parent_weights, loaded.path)
        parent = loaded.version
        log.info("fine-tuning from %s (%s)", loaded.path, parent)

    layout = torch.channels_last if config.channels_last else torch.contiguous_format
    if config.channels_last:
        model.to(memory_format=layout)  # type: ignore[call-overload]  # untyped overload
    if config.precision == "bf16" and device.type == "cpu" and not torch.ops.mkldnn._is_mkldnn_bf16_supported():
        log.warning("bf16 autocast on a CPU without native bf16 support (AVX512-BF16 or AMX) is emulated and slow")
    trained: torch.nn.Module = model
    if ctx.distributed:
        trained = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    if config.compile:
        trained = torch.compile(trained)  # type: ignore[assignment]
    prepare = getattr(source, "prepare", None)
    if callable(prepare):
        prepare(ctx.rank, ctx.world_size, step)
    report = getattr(source, "report_losses", None)
    latent_shapes = model.latent_shapes()
    params = [p for p in model.parameters() if p.requires_grad]
    train_dump = config.model_dump(mode="json")
    checkpoints: list[CheckpointInfo] = []
    first_step = step
    loop_start = time.perf_counter()
    window: list[tuple[float, float, float, float]] = []
    grad_norm = float("nan")
    lr = config.lr

    def save() -> None:
        nonlocal checkpoints
        if ctx.is_main:
            info = write_checkpoint(
                out_dir,
                step=step,
                model_config=arch,
                train_config=train_dump,
                model_state=model.state_dict(),
                ema_state=ema.state_dict(),
                optimizer=optimizer,
                state={
                    "skipped_updates": skipped,
                    "updates": updates,
                    "losses": losses[-config.loss_history :] if config.loss_history else [],
                    "rng": _rng_state(),
                    "parent": parent,
                    "world_size": ctx.world_size,
                    "seed": config.seed,
                },
            )
            checkpoints.append(info)
            if on_checkpoint is not None:
                on_checkpoint(info)
        barrier(ctx)

    model.train()
    last_step = config.steps if stop_at is None else min(config.steps, stop_at)
    while step < last_step:
        lr = config.lr * min(1.0, (step + 1) / config.warmup_steps) if config.warmup_steps else config.lr
        for group in optimizer.param_groups:
            group["lr"] = lr
        batch = source.next_batch(config.batch_size)
        x_part, x_targ, _ = _to_tensors(batch, arch.grid_size, device, config.batch_size)
        x_part, x_targ = x_part.contiguous(memory_format=layout), x_targ.contiguous(memory_format=layout)
        offset = ctx.rank * config.batch_size
        seeds = [derive_seed(config.seed, step, offset + i) for i in range(config.batch_size)]
        noise = draw_noise(seeds, latent_shapes, device)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=config.precision == "bf16"):
            terms = trained(x_part, x_targ, noise.latents, config.match_weight, config.detach_oracle)
        loss = _weighted_mean(terms.loss.float(), batch.weights, device)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        norm = torch.nn.utils.clip_grad_norm_(params, grad_clip)
        grad_norm = float(norm)
        # Every rank sees the same all-reduced gradients, so every rank takes the same decision here.
        if not math.isfinite(grad_norm) or grad_norm >= skip_threshold:
            skipped += 1
            optimizer.zero_grad(set_to_none=True)
            log.warning("step %d: skipped update (grad norm %.4g)", step, grad_norm)
        else:
            optimizer.step()
            update_ema(ema, model, ema_rate(config.ema_rate, updates))
            updates += 1
        per_sample = terms.loss.detach().float().cpu().numpy().astype(float)
        if callable(report):
            report(list(batch.ids), per_sample.tolist())
        step_loss = mean_across(ctx, float(per_sample.mean()), device)
        losses.append(step_loss)
        window.append(
            (
                step_loss,
                float(terms.nll.detach().mean()),
                float(terms.kl_prior.detach().mean()),
                float(terms.kl_match.detach().mean()),
            )
        )
        step += 1
        if on_progress is not None and ctx.is_main and (step % config.log_every == 0 or step == last_step):
            elapsed = time.perf_counter() - loop_start
            means = np.mean(np.array(window), axis=0)
            on_progress(
                TrainProgress(
                    step=step,
                    steps=config.steps,
                    loss=float(means[0]),
                    nll=float(means[1]),
                    kl_prior=float(means[2]),
                    kl_match=float(means[3]),
                    grad_norm=grad_norm,
                    lr=lr,
                    skipped_updates=skipped,
                    steps_per_s=(step - first_step) / elapsed if elapsed > 0 else 0.0,
                    elapsed_s=elapsed,
                )
            )
            window = []
        if should_stop is not None and step < last_step and should_stop():
            break  # the save below writes the checkpoint a resume continues from
        if config.checkpoint_every and step % config.checkpoint_every == 0 and step < last_step:
            save()
    if step > first_step or (resume_from is None and config.steps == 0):
        save()
    elif resume_from is not None and ctx.is_main:
        checkpoints.append(CheckpointInfo(resume_from, read_checkpoint(resume_from).version, step))
    seconds = time.perf_counter() - started
    loop_seconds = time.perf_counter() - loop_start
    last = checkpoints[-1] if checkpoints else None
    return TrainResult(
        run_dir=out_dir,
        checkpoint=last.path if last else None,
        version=last.version if last else None,
        step=step,
        steps_run=step - first_step,
        skipped_updates=skipped,
        final_loss=float(np.mean(losses[-10:])) if losses else None,
        seconds=seconds,
        steps_per_s=(step - first_step) / loop_seconds if loop_seconds > 0 and step > first_step else 0.0,
        parent=parent,
        checkpoints=checkpoints,
    )
