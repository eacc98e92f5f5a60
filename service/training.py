"""Service glue for stage 2: train the world model from the replay buffer, publish and register the checkpoint,
and evaluate a version on a buffer split in the paper's Table 3 layout.

Layout under ``settings.checkpoint_dir / "world-model"``:

* ``runs/<preset>-<UTC time>/`` — a training run folder (``step-XXXXXXXX/`` checkpoints and ``latest``), what
  ``--resume`` continues;
* ``<version>/`` — the published checkpoint of a finished run (what serves: config, EMA weights, state), immutable,
  the path the registry records;
* ``rounds/round-<n>-job-<id>/`` — a continual round's run folder, removed once the round is decided
  (``service.retention``), as are finished ``runs/`` but the newest of each preset.

Batches are drawn from the buffer's training split with the configured sampling strategy, each sample's past and
target given one identical augmentation. What is trained, and how, is the settings' recipe
(:func:`get_train_recipe`); :func:`build_train_config` is the one place a service run's ``TrainConfig`` is made.
"""

from __future__ import annotations

import datetime as dt
import logging
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from durable.atomic import atomic_folder
from perception.augment import AugmentParams
from perception.geometry import SampleGeometry
from service.continual import ReplayMixSource
from service.errors import ConflictError, NotFoundError
from service.ingestion import sample_geometry
from service.registry import WORLD_MODEL, resolve_checkpoint
from service.settings import Settings
from worldmodel.recipe import LrSchedule, TrainRecipe, check_geometries

if TYPE_CHECKING:
    from replay.buffer import ReplayBuffer
    from service.runtime import Runtime
    from worldmodel.train import BatchSource, TrainConfig, TrainProgress, TrainResult

log = logging.getLogger(__name__)

KIND = WORLD_MODEL
RUNS = "runs"
EVAL_CHUNK = 16  # states loaded from the buffer at a time during evaluation

Augment = Callable[[NDArray[np.float32], np.random.Generator], NDArray[np.float32]]


def world_model_root(settings: Settings) -> Path:
    return settings.checkpoint_dir / KIND


def get_train_recipe(settings: Settings, preset: str | None = None) -> TrainRecipe:
    """The training recipe the settings describe (geometry from ``perception``, the rest from ``worldmodel``).

    ``preset`` overrides the settings' (a fine-tune keeps its parent's). Raises
    :class:`~worldmodel.errors.GeometryMismatchError` when the preset's grid is not the perception grid.
    """
    wm = settings.worldmodel
    aug = wm.augment
    return TrainRecipe(
        preset=preset or wm.preset,
        geometry=sample_geometry(settings),
        batch_size=wm.batch_size,
        lr=LrSchedule(peak=wm.lr, warmup_fraction=wm.warmup_fraction, max_warmup_steps=wm.max_warmup_steps),
        augment=AugmentParams(**aug.model_dump(exclude={"enabled"})) if aug.enabled else None,
        likelihood=wm.likelihood,
        steps=wm.steps,
    )


def build_train_config(
    settings: Settings, *, steps: int, seed: int, checkpoint_every: int | None = None, preset: str | None = None
) -> TrainConfig:
    """The ``TrainConfig`` of a service training run (``pwm train``, every continual round, the bootstrap)."""
    wm = settings.worldmodel
    return get_train_recipe(settings, preset).train_config(
        steps=steps, seed=seed, device=wm.device, num_threads=wm.num_threads, checkpoint_every=checkpoint_every
    )


def augmentation(settings: Settings) -> Augment | None:
    """The recipe's training augmentation for (past + target) channel stacks; None when it is switched off."""
    return get_train_recipe(settings).augmenter()


def replay_source(settings: Settings, buffer: ReplayBuffer) -> ReplayMixSource:
    """Batches from the whole training split with the settings' sampling strategy, augmentation and label-source
    weights: what a plain training run (not a round, which mixes new and old samples) trains on."""
    wm = settings.worldmodel
    return ReplayMixSource(
        buffer,
        [],
        new_fraction=0.0,
        strategy=settings.scheduler.strategy,
        seed=wm.seed,
        augment=augmentation(settings),
        source_weights=wm.label_source_weights,
    )


def check_buffer_geometry(buffer: object, expected: SampleGeometry) -> None:
    """Refuse to train on a buffer whose logs were ingested with another geometry than the recipe's.

    Ingestion records each log's geometry in its ``info`` (logs from before that are not checked; a wrong grid
    size still fails on the first batch).
    """
    logs = getattr(buffer, "logs", None)
    if not callable(logs):
        return
    found = []
    for record in logs():
        geometry = (record.info or {}).get("geometry")
        if isinstance(geometry, dict):
            found.append((record.original_name, SampleGeometry(**geometry)))
    check_geometries(expected, found)


def _new_run_dir(root: Path, preset: str) -> Path:
    run_id = os.environ.get("TORCHELASTIC_RUN_ID")
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and run_id:
        # Under torchrun every rank must name the same folder (rank 0 writes, all resume from it).
        return root / RUNS / f"{preset}-torchrun-{run_id}"
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%S%fZ")
    return root / RUNS / f"{preset}-{stamp}"


def _resumable_run(root: Path, preset: str) -> Path | None:
    """The run folder of ``preset`` whose latest checkpoint was written last."""
    runs = [r for r in (root / RUNS).glob(f"{preset}-*") if (r / "latest").is_file()] if (root / RUNS).is_dir() else []
    return max(runs, key=lambda r: (r / "latest").stat().st_mtime_ns, default=None)


def publish_checkpoint(checkpoint: Path, root: Path, version: str) -> Path:
    """Copy what serves of a run's checkpoint (``SERVED_FILES``: no raw weights or optimizer state, which only a
    resume of the run reads) to ``root/<version>``, whole or not at all (``durable.atomic_folder``)."""
    from worldmodel.checkpoint import SERVED_FILES

    final = root / version
    if final.is_dir():
        return final  # versions name their weights' digest: the same version is the same checkpoint
    with atomic_folder(final) as tmp:
        for name in SERVED_FILES:
            shutil.copy2(checkpoint / name, tmp / name)
    return final


def torch_rank() -> int:
    import torch.distributed as dist

    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def _is_worker_rank() -> bool:
    return torch_rank() != 0


@dataclass(frozen=True)
class TrainRequest:
    """What one training run is asked for beyond the settings (``pwm train``'s flags, a round's job): ``steps``
    None takes the settings' (stage 1: for each of its two models); ``resume`` continues the newest run, else
    ``init_from`` (a checkpoint folder, a registered version or ``"current"``) seeds the weights."""

    steps: int | None = None
    resume: bool = False
    init_from: str | Path | None = None


@dataclass(frozen=True)
class ScoreRequest:
    """What ``pwm evaluate`` scores, on a buffer split or on a drive: ``model`` a checkpoint folder, a registered
    version or None (the promoted model); ``n_samples`` worlds for each of up to ``max_states`` evenly spaced
    states, state i sampled with seed ``seed + i`` so that two models are compared on identical noise."""

    model: str | Path | None = None
    n_samples: int = 32
    max_states: int = 64
    seed: int = 0


@dataclass(frozen=True)
class TrainedVersion:
    """What :func:`train_and_register` made: the run's result, the published folder, and what the registry did."""

    result: TrainResult
    published: Path | None  # None: the run produced no checkpoint (a torchrun rank other than 0 writes none)
    metrics: dict[str, Any] = field(default_factory=dict)  # what the registry records under ``metrics["train"]``
    registered: bool = False
    promoted: bool = False


def train_and_register(
    rt: Runtime,
    source: BatchSource,
    config: TrainConfig,
    run_dir: Path,
    *,
    resume: bool,
    init_from: Path | None = None,
    parent: str | None = None,
    on_progress: Callable[[TrainProgress], None] | None = None,
    register: bool = True,
    train_metrics: dict[str, Any] | None = None,
    should_stop: Callable[[], bool] | None = None,
    auto_promote: bool = True,
) -> TrainedVersion:
    """The one path from training to a registered world-model version (``pwm train`` and a round's fine-tune job).

    Trains ``config`` on batches from ``source`` in ``run_dir`` (``resume``: continue its newest checkpoint, else a
    fresh run), starting from the checkpoint ``init_from`` when given; publishes the final checkpoint as an
    immutable ``<root>/<version>`` folder and, with ``register``, records it in the registry (the first world model
    of a registry is promoted by it; every later one waits for a round's evaluate job). ``parent``: the version the
    registry records as the parent (default: the one the checkpoint names). ``train_metrics``: extra figures stored
    beside the run's under ``metrics["train"]``. Refuses a buffer ingested with another geometry than the recipe's.
    ``should_stop``: asked after every step; once True the run checkpoints and stops early, and nothing is published
    (a partial run is not a version): the result's ``step`` is below ``config.steps`` and a resume continues it.
    ``auto_promote`` False: even the registry's first world model stays a candidate (a round's, which its evaluate
    job promotes only with a validation score).
    """
    from worldmodel.train import train_world_model  # lazy: torch only when training

    check_buffer_geometry(rt.buffer, sample_geometry(rt.settings))
    result = train_world_model(
        source, config, run_dir, resume=resume, init_from=init_from, on_progress=on_progress, should_stop=should_stop
    )
    if result.checkpoint is None or result.version is None or result.step < config.steps:
        return TrainedVersion(result, None)
    # The registry records an immutable published copy, not a run folder that later checkpoints may prune.
    published = publish_checkpoint(result.checkpoint, world_model_root(rt.settings), result.version)
    metrics = {
        "steps": result.step,
        "final_loss": result.final_loss,
        "skipped_updates": result.skipped_updates,
        "steps_per_s": round(result.steps_per_s, 3),
        **(train_metrics or {}),
    }
    registered = promoted = False
    if register:
        try:
            row = rt.registry.register(
                WORLD_MODEL,
                result.version,
                published,
                config.preset,
                {"train": metrics},
                parent=parent if parent is not None else result.parent,
                auto_promote=auto_promote,
            )
            registered, promoted = True, row.status == "promoted"
        except ConflictError:
            log.info("world model %s was already registered (same weights)", result.version)
    return TrainedVersion(result, published, metrics, registered, promoted)


def train_stage2(
    rt: Runtime,
    request: TrainRequest = TrainRequest(),
    *,
    preset: str | None = None,
    register: bool = True,
    on_progress: Callable[[TrainProgress], None] | None = None,
) -> dict[str, Any]:
    """``pwm train``: train the world model on the buffer's whole training split (plain replay); publish and
    (optionally) register the checkpoint, through :func:`train_and_register`.

    ``request.steps`` and ``preset`` default to ``settings.worldmodel``; ``request.resume`` continues the newest run
    of the preset. Returns a JSON-able summary.
    """
    settings = rt.settings
    wm = settings.worldmodel
    preset_name = preset or wm.preset
    total = request.steps if request.steps is not None else wm.steps
    config = build_train_config(settings, steps=total, seed=wm.seed, preset=preset_name)
    root = world_model_root(settings)
    run_dir = (_resumable_run(root, preset_name) if request.resume else None) or _new_run_dir(root, preset_name)
    source = replay_source(settings, rt.buffer)
    init_from = request.init_from
    parent_dir = resolve_checkpoint(rt.registry, WORLD_MODEL, init_from)[0] if init_from is not None else None
    log.info("training %s for %d steps in %s", preset_name, total, run_dir)
    trained = train_and_register(
        rt,
        source,
        config,
        run_dir,
        resume=request.resume,
        init_from=parent_dir,
        on_progress=on_progress,
        register=register,
    )
    result = trained.result
    if trained.published is None:
        if _is_worker_rank():
            # Under torchrun only rank 0 writes, publishes and registers; the other ranks just report.
            return {"stage": KIND, "rank": torch_rank(), "steps": result.step, "run_dir": str(run_dir)}
        raise NotFoundError(f"training in {run_dir} produced no checkpoint")
    return {
        "stage": KIND,
        "version": result.version,
        "parent": result.parent,
        "preset": preset_name,
        "path": str(trained.published),
        "run_dir": str(run_dir),
        "steps": result.step,
        "steps_run": result.steps_run,
        "final_loss": result.final_loss,
        "skipped_updates": result.skipped_updates,
        "steps_per_s": round(result.steps_per_s, 3),
        "seconds": round(result.seconds, 3),
        "registered": trained.registered,
        "promoted": trained.promoted,
    }


def evaluate_model(
    rt: Runtime,
    request: ScoreRequest = ScoreRequest(),
    *,
    split: str = "val",
    on_progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Table 3 of a world model on up to ``request.max_states`` evenly spaced states of a buffer split."""
    from service.continual import score_buffer_states, validation_ids
    from worldmodel.metrics import sample_counts_up_to
    from worldmodel.model import WorldModel

    path, version = resolve_checkpoint(rt.registry, WORLD_MODEL, request.model)
    model = WorldModel.load(path, device=rt.settings.worldmodel.device)
    buf = rt.buffer
    ids = validation_ids(buf.ids(split=split), request.max_states)
    if not ids:
        raise NotFoundError(f"the replay buffer has no {split!r} samples to evaluate on")
    n = min(int(request.n_samples), model.max_samples)
    scores = score_buffer_states(
        model, buf, ids, n, sample_counts_up_to(n), seed=request.seed, on_progress=on_progress, chunk=EVAL_CHUNK
    )
    table, by_source = scores.table, scores.by_label_source
    per_source = "; ".join(
        f"{source}: " + (f"{v:.1f}" if (v := t.value("mean_unobserved", n)) is not None else "n/a")
        for source, t in by_source.items()
    )
    return {
        "version": model.version if version is None else version,
        "path": str(path),
        "preset": model.preset,
        "split": split,
        "n_samples": n,
        "states": len(ids),
        "table": table.as_dict(),
        "by_label_source": {source: t.as_dict() for source, t in by_source.items()},
        "text": table.as_text(f"road IoU (%) of {model.version}, {split} split")
        + f"\nunobserved mean-of-{n} by label source ({per_source})",
    }
