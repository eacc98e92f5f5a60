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

from replay.errors import BlobError, ReplayError
from service.errors import ConflictError, NoModelError, ServiceError
from service.registry import NO_PROMOTED, PSEUDO_GT, resolve_checkpoint
from service.settings import Settings
from service.training import TrainRequest
from worldmodel.errors import WorldModelError
from worldmodel.pseudo_gt import PseudoGroundTruth, Stage1Batch, Stage1Config, latest_checkpoint
from worldmodel.pseudo_gt import train_stage1 as train_stage1_models

if TYPE_CHECKING:
    from replay.buffer import ReplayBuffer
    from service.registry import ModelRegistry
    from service.runtime import Runtime

log = logging.getLogger(__name__)

KIND = PSEUDO_GT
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
    stopped: bool = False  # ``should_stop`` said so before every candidate was done (the rest stays stale)


class BufferPairSource:
    """A stage-1 ``Stage1Source`` over the replay buffer: (x_past, x_full) pairs of one split.

    ``record`` False keeps the draws out of the buffer's sampling statistics (a holdout, not training use).
    """

    def __init__(
        self,
        buffer: ReplayBuffer,
        strategy: str = "uniform",
        split: str = "train",
        seed: int = 0,
        record: bool = True,
    ) -> None:
        self.buffer = buffer
        self.strategy = strategy
        self.split = split
        self.record = record
        self.rng = np.random.default_rng(seed)

    def next_batch(self, batch_size: int) -> Stage1Batch:
        batch = self.buffer.sample(
            batch_size, strategy=self.strategy, split=self.split, rng=self.rng, record=self.record
        )
        return Stage1Batch(np.asarray(batch.x_past, np.float32), np.asarray(batch.x_full, np.float32))


def stage1_root(settings: Settings) -> Path:
    return settings.checkpoint_dir / KIND


def _configure_threads(settings: Settings) -> None:
    if settings.worldmodel.num_threads is not None:
        torch.set_num_threads(settings.worldmodel.num_threads)


# What ``on_progress`` receives: one JSON-able dict, ready for ``JobQueue.heartbeat(progress=...)``.
ProgressFn = Callable[[dict[str, Any]], None]
PROGRESS_EVERY_S = 1.0  # a job heartbeat per optimiser step would hammer the database


class _Throttled:
    """Passes progress on at most once per ``PROGRESS_EVERY_S``, and always at the end of a phase."""

    def __init__(self, sink: ProgressFn | None) -> None:
        self.sink = sink
        self.last = float("-inf")

    def __call__(self, update: dict[str, Any], final: bool) -> None:
        now = time.monotonic()
        if self.sink is not None and (final or now - self.last >= PROGRESS_EVERY_S):
            self.last = now
            self.sink(update)


# pseudo_gt settings of the service's own: not fields of a stage-1 TrainConfig (``skips`` is the structure model's).
_SERVICE_ONLY = {"regenerate_batch", "mode_score_states", "skips"}


def get_stage1_config(settings: Settings, grid_size: int, steps: int | None = None) -> Stage1Config:
    """The stage-1 config the settings describe for ``grid_size``: every other ``pseudo_gt`` setting is the
    training field of its name (a setting without one fails here); ``steps``, when given, is each model's steps."""
    pg = settings.pseudo_gt
    train = pg.model_dump(exclude=_SERVICE_ONLY)
    if steps is not None:
        train.update(structure_steps=steps, texture_steps=steps)
    return Stage1Config.for_grid(grid_size, skips=pg.skips, seed=settings.worldmodel.seed, **train)


def train_stage1(
    rt: Runtime, request: TrainRequest = TrainRequest(), *, on_progress: ProgressFn | None = None
) -> dict[str, Any]:
    """Train stage 1 on the buffer's (x_past, x_full) training pairs; register and promote the new version.

    ``request.steps`` is the number of optimiser steps for each of the two models (structure, then texture); None
    takes ``settings.pseudo_gt``'s. ``request.resume`` continues the newest stage-1 checkpoint (optimiser state
    included); otherwise ``request.init_from`` (a registered version or a checkpoint folder) seeds the weights.
    ``on_progress`` gets ``{"stage", "phase", "step", "steps", "losses"}`` dicts.
    Returns a JSON-able summary with at least ``version``, ``path`` and ``losses``.
    """
    settings, buffer, registry = rt.settings, rt.buffer, rt.registry
    steps, init_from = request.steps, request.init_from
    _configure_threads(settings)
    progress = _Throttled(on_progress)

    def report(phase: str, step: int, total: int, losses: dict[str, float]) -> None:
        update = {"stage": KIND, "phase": phase, "step": step, "steps": total, "losses": _finite(losses)}
        progress(update, final=step == total)

    init_path = _checkpoint(settings, registry, init_from) if init_from is not None else None
    source = BufferPairSource(buffer, seed=settings.worldmodel.seed)
    # The grid comes from the data, not the settings: the buffer may hold samples of an earlier grid setting.
    grid_size = int(source.next_batch(1).x_full.shape[-1])
    config = get_stage1_config(settings, grid_size, steps)
    pg = settings.pseudo_gt
    # The prior modes are scored on the validation split when it has pairs (logs training never saw).
    holdout = BufferPairSource(buffer, split="val", seed=settings.worldmodel.seed + 1, record=False)
    has_holdout = bool(buffer.ids(split="val"))
    result = train_stage1_models(
        source,
        config,
        stage1_root(settings),
        resume=request.resume,
        init_from=init_path,
        device=settings.worldmodel.device,
        on_progress=report,
        holdout=holdout if has_holdout else None,
        score_states=pg.mode_score_states,
    )
    losses = {
        "structure": result.structure_loss,
        "texture_mse": result.texture_mse,
        "adversarial": _tail(result.losses.get("adversarial", [])),
        "discriminator": _tail(result.losses.get("discriminator", [])),
    }
    metrics = {
        **{f"{k}_loss": v for k, v in losses.items()},
        "structure_steps": result.structure_steps,
        "texture_steps": result.texture_steps,
        "seconds": round(result.seconds, 3),
        "mode": result.mode,
    }
    preset = f"stage1-{grid_size}"
    try:
        registry.register(KIND, result.version, result.path, preset, metrics, parent=result.parent)
    except ConflictError:
        log.info("stage-1 version %s was already registered (identical weights)", result.version)
    # A newer stage 1 has seen more data; no evaluation gate applies to it, so it is promoted at once.
    registry.promote(result.version, kind=KIND)
    return {
        "stage": KIND,
        "version": result.version,
        "parent": result.parent,
        "path": str(result.path),
        "grid_size": grid_size,
        "skipped_steps": result.skipped_steps,
        "losses": losses,
        **metrics,
    }


def _finite(losses: dict[str, float]) -> dict[str, float | None]:
    return {k: (float(v) if np.isfinite(v) else None) for k, v in losses.items()}


def _tail(values: list[float]) -> float | None:
    if not values:
        return None
    return float(np.mean(values[-max(1, len(values) // 10) :]))


def _checkpoint(settings: Settings, registry: ModelRegistry, ref: str | Path) -> Path:
    """A stage-1 checkpoint folder: a folder path, a registered version or a version folder under the root."""
    return resolve_checkpoint(registry, KIND, ref, root=stage1_root(settings))[0]


def current_pseudo_gt(
    settings: Settings,
    registry: ModelRegistry,
    version: str | None = None,
    device: str | None = None,
) -> PseudoGroundTruth:
    """The named (or else the promoted, or else the newest) stage-1 model; ``NoModelError`` when none exists."""
    device = device or settings.worldmodel.device
    if version is not None:
        return PseudoGroundTruth.load(_checkpoint(settings, registry, version), device=device)
    promoted = registry.current(KIND)
    if promoted is not None:
        return PseudoGroundTruth.load(Path(promoted.path), device=device)
    folder = latest_checkpoint(stage1_root(settings))
    if folder is None:
        raise NoModelError(NO_PROMOTED[KIND])
    return PseudoGroundTruth.load(folder, device=device)


def regenerate_buffer(
    buffer: ReplayBuffer,
    model: PseudoGroundTruth,
    mode: RegenerationMode = "stale",
    batch_size: int = 16,
    on_progress: ProgressFn | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> RegenerationReport:
    """Write x_star for the buffer's stale (or all) entries, tagged with ``model.version``.

    A batch that cannot be read is retried one sample at a time, so one missing or corrupt blob skips only its
    own entry (reported with the reason); it stays stale and is retried next time. In stale mode a second run
    right after the first writes nothing, so a pass stopped by ``should_stop`` (asked between batches; the report
    says ``stopped``) is resumed by running it again.
    """
    if mode not in ("stale", "all"):
        raise ServiceError(f"unknown regeneration mode {mode!r}; use 'stale' or 'all'")
    start = time.perf_counter()
    progress = _Throttled(on_progress)
    ids = list(buffer.stale_ids(model.version)) if mode == "stale" else list(buffer.ids())
    skipped: list[SkippedSample] = []
    processed = 0
    stopped = False
    for offset in range(0, len(ids), batch_size):
        if offset and should_stop is not None and should_stop():
            stopped = True
            break
        chunk = ids[offset : offset + batch_size]
        processed += _regenerate_chunk(buffer, model, chunk, skipped)
        done = min(offset + batch_size, len(ids))
        progress({"stage": KIND, "phase": "regenerate", "done": done, "total": len(ids)}, final=done == len(ids))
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
        stopped=stopped,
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
    rt: Runtime,
    *,
    mode: RegenerationMode = "stale",
    version: str | None = None,
    on_progress: ProgressFn | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> dict[str, Any]:
    """Regenerate x_star in the buffer with stage-1 ``version`` (default: the promoted one); a JSON-able report.

    Entries with a missing or corrupt blob are listed under ``skipped`` and stay stale; they are not fatal.
    ``should_stop`` (asked between batches) ends the pass early, with ``stopped`` true in the report.
    """
    settings = rt.settings
    _configure_threads(settings)
    model = current_pseudo_gt(settings, rt.registry, version)
    report = regenerate_buffer(
        rt.buffer,
        model,
        mode,
        batch_size=settings.pseudo_gt.regenerate_batch,
        on_progress=on_progress,
        should_stop=should_stop,
    )
    return report.model_dump(mode="json")
