"""Where a training run starts from: fresh, resumed exactly from its own latest checkpoint, or fine-tuned from a
parent's EMA weights; and the counters and RNG states a checkpoint carries so that a resume continues exactly.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from worldmodel.checkpoint import (
    LoadedCheckpoint,
    load_optimizer_meta,
    load_tensors,
    optimizer_from_tensors,
    read_checkpoint,
)
from worldmodel.errors import CheckpointError
from worldmodel.presets import ModelConfig

log = logging.getLogger(__name__)


@dataclass
class TrainingState:
    """What the steps move on and a checkpoint records: the step, the skipped and applied updates (the EMA's
    rate warms up over the applied ones), the loss history and the parent version a fine-tune started from."""

    step: int = 0
    skipped: int = 0
    updates: int = 0
    losses: list[float] = field(default_factory=list)
    parent: str | None = None


def rng_state() -> dict[str, Any]:
    """The torch RNG states (CPU and every CUDA device) as JSON-ready lists."""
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
        hint = (
            f"; it is preset {other.name!r} and this run's is {config.name!r}: train with preset {other.name!r} "
            "to start from it"
            if other.name != config.name
            else ""
        )
        raise CheckpointError(f"checkpoint {where} has a different architecture ({', '.join(differing)} differ){hint}")


def starting_state(
    resume_from: Path | None,
    init_from: Path | None,
    arch: ModelConfig,
    model: torch.nn.Module,
    ema: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    device: torch.device,
) -> TrainingState:
    """Resume from the run's own checkpoint ``resume_from`` (weights, EMA, optimizer, RNG, counters), else
    fine-tune from ``init_from`` (a checkpoint or run folder), else start fresh."""
    origin = resume_from if resume_from is not None else init_from
    if origin is None:
        return TrainingState()
    loaded = read_checkpoint(Path(origin), resumable=resume_from is not None)
    _check_same_architecture(arch, loaded.model, loaded.path)
    if resume_from is not None:
        return _resume(loaded, model, ema, optimizer, device)
    return _fine_tune(loaded, model, ema, device)


def _resume(
    loaded: LoadedCheckpoint,
    model: torch.nn.Module,
    ema: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    device: torch.device,
) -> TrainingState:
    """Load weights, EMA and optimizer from the run's checkpoint, restore the RNG, and return its counters."""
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
    state = TrainingState(
        step=step,
        skipped=skipped,
        updates=int(loaded.state.get("updates", step - skipped)),
        losses=[float(x) for x in loaded.state.get("losses", [])],
        parent=loaded.state.get("parent"),
    )
    _restore_rng(loaded.state.get("rng", {}))
    log.info("resuming %s at step %d", loaded.path, step)
    return state


def _fine_tune(
    loaded: LoadedCheckpoint, model: torch.nn.Module, ema: torch.nn.Module, device: torch.device
) -> TrainingState:
    """Start weights and EMA from the parent's EMA weights; the optimizer and counters stay fresh."""
    parent_weights = load_tensors(loaded.path, "ema.safetensors", device)
    _load_weights(model, parent_weights, loaded.path)
    _load_weights(ema, parent_weights, loaded.path)
    log.info("fine-tuning from %s (%s)", loaded.path, loaded.version)
    return TrainingState(parent=loaded.version)
