"""Service glue for stage 1: train the pseudo-ground-truth models from the replay buffer, and regenerate x_star
through the buffer, tagged with the stage-1 version so the buffer always knows which entries are stale.

Checkpoints live under ``settings.checkpoint_dir / "pseudo-gt" / <version>``; each trained version is registered
(kind ``pseudo-gt``) and promoted, since a newer stage 1 has seen more data and no evaluation gate applies to it.
Regeneration uses the promoted version (or the newest checkpoint when no registry row exists).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import torch
from pydantic import BaseModel

from replay.db import make_engine, session_factory
from replay.errors import BlobError, ReplayError
from service.errors import ConflictError, NoModelError
from service.registry import ModelRegistry
from service.settings import Settings
from worldmodel.errors import WorldModelError
from worldmodel.pseudo_gt import PseudoGroundTruth, Stage1Batch, Stage1Config, latest_checkpoint
from worldmodel.pseudo_gt import train_stage1 as train_stage1_models

if TYPE_CHECKING:
    from replay.buffer import ReplayBuffer

log = logging.getLogger(__name__)

KIND = "pseudo-gt"
RegenerationMode = Literal["stale", "all"]


class SkippedSample(BaseModel):
    """A buffer entry regeneration could not fill, and why (missing or corrupt blob, evicted meanwhile...)."""

    id: int
    reason: str


class RegenerationReport(BaseModel):
    """What one regeneration pass did."""

    mode: RegenerationMode
    version: str
    candidates: int  # entries selected (stale ones, or all)
    processed: int  # x_star written
    skipped: list[SkippedSample]
    seconds: float
    samples_per_s: float


class BufferPairSource:
    """A stage-1 ``Stage1Source`` over the replay buffer: (x_past, x_full) pairs of the training split."""

    def __init__(self, buffer: ReplayBuffer, strategy: str = "uniform", split: str = "train", seed: int = 0) -> None:
        self.buffer = buffer
        self.strategy = strategy
        self.split = split
        self.rng = np.random.default_rng(seed)

    def next_batch(self, batch_size: int) -> Stage1Batch:
        batch = self.buffer.sample(batch_size, strategy=self.strategy, split=self.split, rng=self.rng)
        return Stage1Batch(np.asarray(batch.x_past, np.float32), np.asarray(batch.x_full, np.float32))


def stage1_root(settings: Settings) -> Path:
    return settings.checkpoint_dir / KIND


def open_buffer(settings: Settings) -> ReplayBuffer:
    """The replay buffer the settings describe (runs migrations on open)."""
    from replay.buffer import ReplayBuffer  # lazy: the CLI imports this module for every command

    r = settings.replay
    return ReplayBuffer(
        settings.resolved_database_url,
        settings.blob_dir,
        capacity_samples=r.capacity_samples,
        capacity_bytes=r.capacity_bytes,
        eviction=r.eviction,
        val_fraction=r.val_fraction,
        seed=r.seed,
    )


def open_registry(settings: Settings) -> ModelRegistry:
    return ModelRegistry(session_factory(make_engine(settings.resolved_database_url)))


def _configure_threads(settings: Settings) -> None:
    if settings.worldmodel.num_threads is not None:
        torch.set_num_threads(settings.worldmodel.num_threads)


def train_stage1(settings: Settings, steps: int | None, resume: bool) -> dict[str, Any]:
    """Train stage 1 on the buffer's training split; register and promote the new version.

    ``steps`` is the number of optimiser steps for each of the two models (structure, then texture); None takes
    the stage-1 defaults. ``resume`` continues the newest stage-1 checkpoint. Returns a JSON-able summary.
    """
    _configure_threads(settings)
    buffer = open_buffer(settings)
    source = BufferPairSource(buffer, seed=settings.worldmodel.seed)
    # The grid comes from the data, not the settings: the buffer may hold samples of an earlier grid setting.
    grid_size = int(source.next_batch(1).x_full.shape[-1])
    config = Stage1Config.for_grid(grid_size, seed=settings.worldmodel.seed)
    root = stage1_root(settings)
    result = train_stage1_models(
        source,
        config,
        root,
        resume=resume,
        structure_steps=steps,
        texture_steps=steps,
        device=settings.worldmodel.device,
    )
    metrics = {
        "structure_loss": result.structure_loss,
        "texture_mse": result.texture_mse,
        "structure_steps": result.structure_steps,
        "texture_steps": result.texture_steps,
        "seconds": round(result.seconds, 3),
    }
    registry = open_registry(settings)
    try:
        registry.register(KIND, result.version, result.path, f"stage1-{grid_size}", metrics, parent=result.parent)
    except ConflictError:
        log.info("stage-1 version %s was already registered (identical weights)", result.version)
    registry.promote(result.version, kind=KIND)
    return {
        "stage": "pseudo-gt",
        "version": result.version,
        "parent": result.parent,
        "path": str(result.path),
        "grid_size": grid_size,
        "skipped_steps": result.skipped_steps,
        **metrics,
    }


def current_pseudo_gt(settings: Settings, device: str | None = None) -> PseudoGroundTruth:
    """The promoted stage-1 model (falling back to the newest checkpoint); ``NoModelError`` when none exists."""
    device = device or settings.worldmodel.device
    promoted = open_registry(settings).current(KIND)
    if promoted is not None:
        return PseudoGroundTruth.load(Path(promoted.path), device=device)
    folder = latest_checkpoint(stage1_root(settings))
    if folder is None:
        raise NoModelError("no pseudo-ground-truth model yet: run `pwm train --stage pseudo-gt` first")
    return PseudoGroundTruth.load(folder, device=device)


ProgressFn = Callable[[int, int], None]  # (done, total)


def regenerate_buffer(
    buffer: ReplayBuffer,
    model: PseudoGroundTruth,
    mode: RegenerationMode = "stale",
    batch_size: int = 16,
    on_progress: ProgressFn | None = None,
) -> RegenerationReport:
    """Write x_star for the buffer's stale (or all) entries, tagged with ``model.version``.

    A batch that cannot be read is retried one sample at a time, so one missing or corrupt blob skips only its
    own entry (reported with the reason); it stays stale and is retried next time. In stale mode a second run
    right after the first writes nothing.
    """
    if mode not in ("stale", "all"):
        raise ValueError(f"unknown regeneration mode {mode!r}; use 'stale' or 'all'")
    start = time.perf_counter()
    ids = list(buffer.stale_ids(model.version)) if mode == "stale" else list(buffer.ids())
    skipped: list[SkippedSample] = []
    processed = 0
    for offset in range(0, len(ids), batch_size):
        chunk = ids[offset : offset + batch_size]
        processed += _regenerate_chunk(buffer, model, chunk, skipped)
        if on_progress is not None:
            on_progress(min(offset + batch_size, len(ids)), len(ids))
    seconds = time.perf_counter() - start
    for item in skipped:
        log.warning("x_star not regenerated for sample %d: %s", item.id, item.reason)
    return RegenerationReport(
        mode=mode,
        version=model.version,
        candidates=len(ids),
        processed=processed,
        skipped=skipped,
        seconds=seconds,
        samples_per_s=processed / seconds if seconds > 0 else 0.0,
    )


def _regenerate_chunk(
    buffer: ReplayBuffer, model: PseudoGroundTruth, ids: Sequence[int], skipped: list[SkippedSample]
) -> int:
    try:
        batch = buffer.get(list(ids))
        pairs = [([int(i) for i in batch.ids], batch.x_full)]
    except (ReplayError, OSError, ValueError) as exc:
        if len(ids) == 1:
            skipped.append(SkippedSample(id=int(ids[0]), reason=_reason(exc)))
            return 0
        pairs = []
        for sample_id in ids:  # find the bad entries; the good ones still get their x_star
            try:
                pairs.append(([int(sample_id)], buffer.get([sample_id]).x_full))
            except (ReplayError, OSError, ValueError) as one:
                skipped.append(SkippedSample(id=int(sample_id), reason=_reason(one)))
    written = 0
    while pairs:
        chunk_ids, x_full = pairs.pop(0)
        try:
            x_star = model.fill(np.asarray(x_full, np.float32))
        except WorldModelError as exc:
            if len(chunk_ids) > 1:  # one unusable state must not cost its whole batch
                pairs.extend(([i], x_full[j : j + 1]) for j, i in enumerate(chunk_ids))
            else:
                skipped.append(SkippedSample(id=chunk_ids[0], reason=_reason(exc)))
            continue
        for sample_id, state in zip(chunk_ids, x_star, strict=True):
            try:
                buffer.set_pseudo_gt(int(sample_id), state, model.version)
                written += 1
            except (ReplayError, OSError, ValueError) as exc:
                skipped.append(SkippedSample(id=int(sample_id), reason=_reason(exc)))
    return written


def _reason(exc: BaseException) -> str:
    kind = "blob" if isinstance(exc, BlobError) else type(exc).__name__
    text = str(exc).strip().splitlines()
    return f"{kind}: {text[0]}" if text else kind


def regenerate(
    settings: Settings, mode: RegenerationMode = "stale", on_progress: ProgressFn | None = None
) -> RegenerationReport:
    """Regenerate x_star in the settings' buffer with the current stage-1 model."""
    _configure_threads(settings)
    buffer = open_buffer(settings)
    model = current_pseudo_gt(settings)
    return regenerate_buffer(buffer, model, mode, on_progress=on_progress)
