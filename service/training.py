"""Service glue for stage 2: train the world model from the replay buffer, publish and register the checkpoint,
and evaluate a version on a buffer split in the paper's Table 3 layout.

Layout under ``settings.checkpoint_dir / "world-model"``:

* ``runs/<preset>-<UTC time>/`` — a training run folder (``step-XXXXXXXX/`` checkpoints and ``latest``), what
  ``--resume`` continues;
* ``<version>/`` — the published checkpoint of a finished run, immutable, the path the registry records.

Batches are drawn from the buffer's training split with the configured sampling strategy, each sample's past and
target given one identical augmentation. What is trained, and how, is the settings' recipe
(:func:`get_train_recipe`); :func:`build_train_config` is the one place a service run's ``TrainConfig`` is made.
"""

from __future__ import annotations

import datetime as dt
import logging
import os
import shutil
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from durable.atomic import atomic_folder
from perception.augment import AugmentParams
from perception.geometry import SampleGeometry
from service.continual import ReplayMixSource
from service.errors import ConflictError, NoModelError, NotFoundError
from service.registry import ModelRegistry
from service.runtime import open_registry, open_runtime
from service.settings import Settings
from worldmodel.recipe import LrSchedule, TrainRecipe, check_geometries

if TYPE_CHECKING:
    from replay.buffer import ReplayBuffer
    from worldmodel.model import WorldModel
    from worldmodel.train import TrainConfig, TrainProgress

log = logging.getLogger(__name__)

KIND = "world-model"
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


def sample_geometry(settings: Settings) -> SampleGeometry:
    """The BEV geometry the perception settings ingest with (a past window is capped at ``memory_m``)."""
    p = settings.perception
    return SampleGeometry(p.grid_size, p.extent_m, min(p.past_m, p.memory_m), p.future_m)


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
    """Copy a run's checkpoint to ``root/<version>``, whole or not at all (``durable.atomic_folder``)."""
    final = root / version
    if final.is_dir():
        return final  # versions name their weights' digest: the same version is the same checkpoint
    with atomic_folder(final) as tmp:
        shutil.copytree(checkpoint, tmp, dirs_exist_ok=True)
    return final


def torch_rank() -> int:
    import torch.distributed as dist

    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def _is_worker_rank() -> bool:
    return torch_rank() != 0


@contextmanager
def _stores(
    settings: Settings, buffer: ReplayBuffer | None, registry: ModelRegistry | None
) -> Iterator[tuple[ReplayBuffer, ModelRegistry]]:
    """The caller's buffer and registry as they are; what is missing is opened for the call (both over one engine
    when neither is given) and closed afterwards."""
    if buffer is None:
        with open_runtime(settings) as rt:
            yield rt.buffer, registry if registry is not None else rt.registry
    else:
        with open_registry(settings, registry) as reg:
            yield buffer, reg


def _parent_checkpoint(registry: ModelRegistry, init_from: str | Path | None) -> Path | None:
    """``init_from`` as a folder, a registered version, or ``"current"`` (the promoted model)."""
    if init_from is None:
        return None
    if Path(init_from).exists():
        return Path(init_from)
    if str(init_from) == "current":
        current = registry.current(KIND)
        if current is None:
            raise NoModelError("no promoted world model to fine-tune from")
        return Path(current.path)
    return Path(registry.get(str(init_from), KIND).path)


def train_stage2(
    settings: Settings,
    *,
    steps: int | None = None,
    preset: str | None = None,
    resume: bool = False,
    init_from: str | Path | None = None,
    buffer: ReplayBuffer | None = None,
    registry: ModelRegistry | None = None,
    on_progress: Callable[[TrainProgress], None] | None = None,
    register: bool = True,
) -> dict[str, Any]:
    """Train the world model on the buffer's training split; publish and (optionally) register the checkpoint.

    ``steps`` and ``preset`` default to ``settings.worldmodel``; ``resume`` continues the newest run of the preset;
    ``init_from`` fine-tunes from a checkpoint folder, a registered version or ``"current"``. The first world model
    registered is promoted by the registry. ``buffer`` and ``registry``: the caller's runtime's; without them
    they are opened from the settings for the call. Returns a JSON-able summary.
    """
    with _stores(settings, buffer, registry) as (buf, reg):
        return _train_stage2(settings, buf, reg, steps, preset, resume, init_from, on_progress, register)


def _train_stage2(
    settings: Settings,
    buf: ReplayBuffer,
    registry: ModelRegistry,
    steps: int | None,
    preset: str | None,
    resume: bool,
    init_from: str | Path | None,
    on_progress: Callable[[TrainProgress], None] | None,
    register: bool,
) -> dict[str, Any]:
    from worldmodel.train import train_world_model  # lazy: torch only when training

    wm = settings.worldmodel
    preset_name = preset or wm.preset
    total = steps if steps is not None else wm.steps
    config = build_train_config(settings, steps=total, seed=wm.seed, preset=preset_name)
    root = world_model_root(settings)
    run_dir = (_resumable_run(root, preset_name) if resume else None) or _new_run_dir(root, preset_name)
    check_buffer_geometry(buf, sample_geometry(settings))
    source = replay_source(settings, buf)
    parent_dir = _parent_checkpoint(registry, init_from)
    log.info("training %s for %d steps in %s", preset_name, total, run_dir)
    result = train_world_model(source, config, run_dir, resume=resume, init_from=parent_dir, on_progress=on_progress)
    if result.checkpoint is None or result.version is None:
        if _is_worker_rank():
            # Under torchrun only rank 0 writes, publishes and registers; the other ranks just report.
            return {"stage": KIND, "rank": torch_rank(), "steps": result.step, "run_dir": str(run_dir)}
        raise NotFoundError(f"training in {run_dir} produced no checkpoint")
    published = publish_checkpoint(result.checkpoint, root, result.version)
    summary: dict[str, Any] = {
        "stage": KIND,
        "version": result.version,
        "parent": result.parent,
        "preset": preset_name,
        "path": str(published),
        "run_dir": str(run_dir),
        "steps": result.step,
        "steps_run": result.steps_run,
        "final_loss": result.final_loss,
        "skipped_updates": result.skipped_updates,
        "steps_per_s": round(result.steps_per_s, 3),
        "seconds": round(result.seconds, 3),
        "registered": False,
        "promoted": False,
    }
    if register:
        train_metrics = {k: summary[k] for k in ("steps", "final_loss", "skipped_updates", "steps_per_s")}
        try:
            row = registry.register(
                KIND, result.version, published, preset_name, {"train": train_metrics}, parent=result.parent
            )
            summary["registered"] = True
            summary["promoted"] = row.status == "promoted"
        except ConflictError:
            log.info("world model %s was already registered (same weights)", result.version)
    return summary


def resolve_model_path(
    settings: Settings, version_or_path: str | Path | None, registry: ModelRegistry | None = None
) -> tuple[Path, str | None]:
    """A checkpoint folder as given, a registered version's folder, or (None) the promoted model's folder."""
    if version_or_path is not None and Path(version_or_path).exists():
        return Path(version_or_path), None
    with open_registry(settings, registry) as reg:
        if version_or_path is None:
            current = reg.current(KIND)
            if current is None:
                raise NoModelError("no promoted world model: train one with `pwm train --stage world-model`")
            return Path(current.path), current.version
        row = reg.get(str(version_or_path), KIND)
        return Path(row.path), row.version


def evaluate_model(
    settings: Settings,
    version_or_path: str | Path | None = None,
    n_samples: int = 32,
    split: str = "val",
    *,
    max_states: int = 64,
    seed: int = 0,
    buffer: ReplayBuffer | None = None,
    registry: ModelRegistry | None = None,
    on_progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Table 3 of a world model on up to ``max_states`` evenly spaced states of a buffer split.

    ``version_or_path`` is a checkpoint folder, a registered version, or None for the promoted model. State i is
    sampled with seed ``seed + i``, so two models are compared on identical noise.
    """
    from worldmodel.model import WorldModel

    path, version = resolve_model_path(settings, version_or_path, registry)
    model = WorldModel.load(path, device=settings.worldmodel.device)
    if buffer is not None:
        return _evaluate(model, buffer, version, path, n_samples, split, max_states, seed, on_progress)
    with open_runtime(settings) as rt:
        return _evaluate(model, rt.buffer, version, path, n_samples, split, max_states, seed, on_progress)


def _evaluate(
    model: WorldModel,
    buf: ReplayBuffer,
    version: str | None,
    path: Path,
    n_samples: int,
    split: str,
    max_states: int,
    seed: int,
    on_progress: Callable[[int, int], None] | None,
) -> dict[str, Any]:
    from service.continual import score_by_label_source, validation_ids
    from worldmodel.metrics import sample_counts_up_to

    ids = validation_ids(buf.ids(split=split), max_states)
    if not ids:
        raise NotFoundError(f"the replay buffer has no {split!r} samples to evaluate on")
    n = min(int(n_samples), model.max_samples)
    table, by_source = score_by_label_source(
        model, buf, ids, n, sample_counts_up_to(n), seed=seed, on_progress=on_progress, chunk=EVAL_CHUNK
    )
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
