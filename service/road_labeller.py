"""The learned road labeller as a versioned service model: train it on the buffer's labelled logs, gate it on
held-out logs, promote it, hand the promoted one to ingestion, and re-label what older labellers labelled.

Training data are the logs whose clouds carried semantic labels (simulated drives, converted SemanticKITTI
scans) and whose files the service still holds, plus any labelled logs named explicitly. Validation-split logs
are the held-out set (the last training log when there is none). A new version is promoted only when it beats the
geometric classifier and the promoted version by ``min_gain`` road-cell IoU points on the same held-out sweeps;
after a promotion every sample labelled by another labeller version or by the geometric fallback is re-labelled
(its log ingested again with the new labeller, states replaced in place).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from perception.ground import GroundRules
from perception.ingest import ingest_log
from perception.labels import LabelMap
from perception.road_features import FeatureSpec
from perception.sample import BevSample
from replay.buffer import ReplayBuffer
from service.errors import NotFoundError
from service.job_payloads import RoadLabellerPayload
from service.jobs import Job, JobQueue
from service.registry import ModelRegistry, ModelVersion
from service.settings import Settings
from service.uploads import log_file_here

if TYPE_CHECKING:  # imported where used at run time: torch loads only when a labeller trains
    from service.runtime import Runtime
    from storage import ObjectStore
    from worldmodel.road_labeller.training import LabelledCells

log = logging.getLogger(__name__)

ROAD_LABELLER = "road-labeller"
ARCHITECTURE = "roadnet"

# The promoted labeller, loaded once per version per process (ingestion asks for it per log).
_loaded: dict[str, Any] = {}


def labeller_root(settings: Settings) -> Path:
    return settings.checkpoint_dir / ROAD_LABELLER


def _label_map(settings: Settings) -> LabelMap:
    p = settings.perception
    return LabelMap.from_lists(p.road_labels, p.dynamic_labels, p.dropped_labels)


def labelled_logs(
    buffer: ReplayBuffer, settings: Settings, uploads: ObjectStore | None = None, *, fetch: bool = True
) -> tuple[list[Path], list[Path]]:
    """(training, held-out) files of the buffer's logs ingested with their own labels and still held: on this
    host's disk, or (``uploads``: hosts sharing a bucket) in the bucket, fetched here unless ``fetch`` is False
    (``service.uploads.log_file_here``)."""
    train: list[Path] = []
    val: list[Path] = []
    for record in buffer.logs():
        if record.status not in ("ok", "partial") or record.info.get("labels") != "labels":
            continue
        path = log_file_here(record, settings.upload_dir, uploads, fetch=fetch)
        if path is not None:
            (val if record.split == "val" else train).append(path)
    return train, val


def promoted_labeller(registry: ModelRegistry, settings: Settings) -> Any | None:
    """The promoted ``LearnedRoadLabeller`` (None when none is promoted or the settings say geometric)."""
    if settings.road_labeller.mode == "geometric":
        return None
    current = registry.current(ROAD_LABELLER)
    if current is None:
        return None
    if current.version not in _loaded:
        from worldmodel.road_labeller.labeller import LearnedRoadLabeller

        _loaded.clear()
        _loaded[current.version] = LearnedRoadLabeller.load(current.path, GroundRules())
    return _loaded[current.version]


def _training_split(
    buffer: ReplayBuffer, settings: Settings, uploads: ObjectStore | None, extra_logs: Sequence[Path]
) -> tuple[list[Path], list[Path]]:
    """(training, held-out) labelled logs: the buffer's split, the extra logs added to training, and one log moved
    across when a side would be empty. Raises ``NotFoundError`` with fewer than two labelled logs."""
    train_logs, val_logs = labelled_logs(buffer, settings, uploads)
    train_logs += [Path(p) for p in extra_logs]
    if not train_logs and not val_logs:
        raise NotFoundError("no labelled log to train the road labeller on: ingest a log with per-point labels first")
    if len(train_logs) + len(val_logs) < 2:
        raise NotFoundError("the road labeller needs two labelled logs: one to learn from, one to hold out")
    if not val_logs:
        val_logs = [train_logs.pop()]
    elif not train_logs:
        train_logs = [val_logs.pop(0)]
    return train_logs, val_logs


def _promoted_iou(current: ModelVersion | None, val: LabelledCells) -> float | None:
    """The promoted labeller's road IoU on the held-out sweeps; None when there is none or it cannot be read."""
    from worldmodel.errors import CheckpointError
    from worldmodel.road_labeller.labeller import LearnedRoadLabeller
    from worldmodel.road_labeller.training import predict, score_cells

    if current is None:
        return None
    try:
        old = LearnedRoadLabeller.load(current.path)
        return score_cells(predict(old.net, val), val.target, val.mask).iou
    except CheckpointError as exc:  # an unreadable promoted checkpoint must not block a better one
        log.warning("promoted road labeller %s cannot be scored: %s", current.version, exc)
        return None


def _gate(
    learned_iou: float, geometric_iou: float, current: ModelVersion | None, current_iou: float | None, min_gain: float
) -> tuple[bool, str]:
    """Whether the new version is promoted (it beats geometric and the promoted one by ``min_gain``), and why."""
    if not learned_iou > geometric_iou + min_gain:
        return False, f"IoU {learned_iou:.1f} does not beat the geometric classifier's {geometric_iou:.1f}"
    if current is not None and current_iou is not None and not learned_iou >= current_iou + min_gain:
        return False, f"IoU {learned_iou:.1f} under {current_iou:.1f} + {min_gain} of the promoted {current.version}"
    reason = f"IoU {learned_iou:.1f} against geometric {geometric_iou:.1f}"
    return True, reason + (f" and promoted {current_iou:.1f}" if current_iou is not None else "")


def train_road_labeller(
    rt: Runtime,
    *,
    extra_logs: Sequence[Path] = (),
    steps: int | None = None,
    on_progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, Any]:
    """Train a labeller version on the runtime's buffer, gate it on the held-out logs and register it (promoted or
    rejected). With the runtime's ``uploads`` (hosts sharing a bucket) a log another host took is fetched from the
    bucket.

    Raises ``NotFoundError`` when no labelled log is available to learn from."""
    from worldmodel.road_labeller.checkpoint import LabellerCheckpoint, save_labeller
    from worldmodel.road_labeller.network import RoadNetConfig
    from worldmodel.road_labeller.training import (
        LabelledCells,
        LabellerTrainConfig,
        collect_cells,
        geometric_scores,
        predict,
        score_cells,
        train_road_net,
    )

    settings, registry = rt.settings, rt.registry
    cfg = settings.road_labeller
    started = time.monotonic()
    train_logs, val_logs = _training_split(rt.buffer, settings, rt.uploads, extra_logs)
    spec, label_map = FeatureSpec(), _label_map(settings)
    odometry = settings.perception.odometry

    def gather(paths: Sequence[Path], stage: str) -> LabelledCells:
        parts = []
        for i, path in enumerate(paths):
            if on_progress is not None:
                on_progress(stage, i, len(paths))
            parts.append(collect_cells(path, label_map, spec, every=cfg.every, odometry=odometry))
        return LabelledCells.concat(parts)

    train, val = gather(train_logs, "collect train"), gather(val_logs, "collect held-out")
    total = steps or cfg.steps
    train_cfg = LabellerTrainConfig(steps=total, batch=cfg.batch, lr=cfg.lr, crop=cfg.crop, seed=cfg.seed)
    net = train_road_net(
        train,
        train_cfg,
        RoadNetConfig(),
        on_progress=(lambda s, _loss: on_progress("train", s, total)) if on_progress is not None else None,
    )
    learned = score_cells(predict(net, val), val.target, val.mask)
    geometric = geometric_scores(val)
    current = registry.current(ROAD_LABELLER)
    current_iou = _promoted_iou(current, val)
    promote, reason = _gate(learned.iou, geometric.iou, current, current_iou, cfg.min_gain)
    metrics = {
        "held_out": {"learned": learned.model_dump(), "geometric": geometric.model_dump(), "current_iou": current_iou},
        "train_logs": [p.name for p in train_logs],
        "held_out_logs": [p.name for p in val_logs],
        "train_sweeps": len(train),
        "held_out_sweeps": len(val),
        "steps": total,
        "decision": "promote" if promote else "reject",
        "reason": reason,
    }
    ckpt = LabellerCheckpoint(RoadNetConfig(), spec, dict(net.state_dict()), 0.5, {"metrics": metrics})
    version, folder = save_labeller(labeller_root(settings), ckpt)
    parent = current.version if current is not None else None
    registry.register(ROAD_LABELLER, version, folder, ARCHITECTURE, metrics=metrics, parent=parent, auto_promote=False)
    if promote:
        registry.promote(version, ROAD_LABELLER)
    else:
        registry.reject(version, ROAD_LABELLER, reason=reason)
    log.info("road labeller %s %s: %s", version, "promoted" if promote else "rejected", reason)
    return {
        "version": version,
        "path": str(folder),
        "promoted": promote,
        "reason": reason,
        "held_out": metrics["held_out"],
        "train_logs": len(train_logs),
        "held_out_logs": len(val_logs),
        "seconds": round(time.monotonic() - started, 1),
    }


def relabel_buffer(
    rt: Runtime,
    *,
    on_progress: Callable[[int, int], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> dict[str, Any]:
    """Re-label every log of the runtime's buffer holding samples of another labeller version or of the geometric
    fallback with the promoted labeller; only those samples change. Resumable: a log done is no longer stale. With
    the runtime's ``uploads`` (hosts sharing a bucket) a log another host took is fetched from the bucket.

    ``should_stop``, asked between logs after the first (so every pass re-labels at least one), ends the pass early
    with ``stopped`` true in the summary; the logs left stay stale for the next pass."""
    settings, buffer = rt.settings, rt.buffer
    labeller = promoted_labeller(rt.registry, settings)
    if labeller is None:
        return {"version": None, "logs": 0, "samples": 0, "reason": "no road labeller promoted"}
    stale = buffer.relabel_stale_logs(labeller.version)
    changed = skipped = 0
    attempted = len(stale)  # the logs this pass took up: fewer when it stopped early
    if on_progress is not None:
        on_progress(0, len(stale))
    for i, log_id in enumerate(stale):
        if i and should_stop is not None and should_stop():
            attempted = i
            break
        relabelled = _relabel_log(rt, labeller, log_id)
        if relabelled is None:
            skipped += 1
        else:
            changed += relabelled
        if on_progress is not None:  # after the log, so a pass that stops early reports the logs it did
            on_progress(i + 1, len(stale))
    summary = {"version": labeller.version, "logs": attempted - skipped, "logs_missing": skipped, "samples": changed}
    return {**summary, "stopped": True} if attempted < len(stale) else summary


def _relabel_log(rt: Runtime, labeller: Any, log_id: int) -> int | None:
    """Re-label one log's samples with ``labeller``: how many changed, or None when its file is gone."""
    from service.ingestion import get_ingest_config

    settings, buffer = rt.settings, rt.buffer
    record = buffer.log(log_id)
    path = log_file_here(record, settings.upload_dir, rt.uploads)
    if path is None:
        log.warning("log %d (%s): file gone, its samples keep their labels", log_id, record.original_name)
        return None
    config = replace(get_ingest_config(settings), road_labeller=labeller, log_name=record.original_name)
    changed = 0
    batch: list[BevSample] = []
    with ingest_log(path, config) as run:
        for sample in run:
            batch.append(sample)
            if len(batch) >= settings.replay.insert_batch:
                changed += buffer.relabel(log_id, batch)
                batch = []
    return changed + buffer.relabel(log_id, batch)


def labeller_job_due(
    buffer: ReplayBuffer, registry: ModelRegistry, settings: Settings, uploads: ObjectStore | None = None
) -> RoadLabellerPayload | None:
    """The payload of a ``road-labeller`` job worth queuing now, or None.

    Training is due when at least two labelled logs are held and the newest labeller version learned from fewer
    (new labelled data arrived), but only once a world model is promoted, so a fresh installation's first model is
    not delayed. Re-labelling alone is due when the promoted labeller has stale samples whose logs are still on
    disk or in the bucket (after a rollback through the API, say). Nothing is downloaded to decide."""
    if settings.road_labeller.mode == "geometric" or registry.current("world-model") is None:
        return None
    train, val = labelled_logs(buffer, settings, uploads, fetch=False)
    available = len(train) + len(val)
    versions = registry.list(ROAD_LABELLER)
    newest = max(versions, key=lambda v: v.id) if versions else None
    seen = 0
    if newest is not None:
        seen = len(newest.metrics.get("train_logs", [])) + len(newest.metrics.get("held_out_logs", []))
    if available >= 2 and available > seen:
        reason = f"{available} labelled logs; the newest labeller learned from {seen}"
        return RoadLabellerPayload(reason=reason, key=f"train:{available}")
    current = registry.current(ROAD_LABELLER)
    if current is not None:
        stale = [buffer.log(i) for i in buffer.relabel_stale_logs(current.version)]
        if any(log_file_here(r, settings.upload_dir, uploads, fetch=False) is not None for r in stale):
            reason = f"{len(stale)} logs labelled by another labeller than {current.version}"
            return RoadLabellerPayload(reason=reason, relabel_only=True, key=f"relabel:{current.version}")
    return None


def queue_labeller_job(
    buffer: ReplayBuffer,
    registry: ModelRegistry,
    queue: JobQueue,
    settings: Settings,
    uploads: ObjectStore | None = None,
) -> Job | None:
    """Queue the due ``road-labeller`` job (see :func:`labeller_job_due`); each key runs once, whatever its
    outcome, so a labeller that keeps losing its gate or a log that cannot be re-labelled is not retried forever."""
    payload = labeller_job_due(buffer, registry, settings, uploads)
    if payload is None:
        return None
    return queue.enqueue(
        ROAD_LABELLER, payload.dump(), unique_on="key", unique_among=("queued", "running", "done", "failed")
    )


class LabellerTrigger:
    """Queues the due ``road-labeller`` job from the worker's idle tick, looking at most once every
    ``road_labeller.check_every_s``: the check reads every log record and labeller version, and labelled data
    arrive a log at a time, so a check per tick (seconds apart) would mostly repeat the last answer."""

    def __init__(
        self,
        buffer: ReplayBuffer,
        registry: ModelRegistry,
        queue: JobQueue,
        settings: Settings,
        clock: Callable[[], float] = time.monotonic,
        uploads: ObjectStore | None = None,
    ) -> None:
        self._args = (buffer, registry, queue, settings, uploads)
        self._every = settings.road_labeller.check_every_s
        self._clock = clock
        self._last: float | None = None

    def tick(self) -> Job | None:
        now = self._clock()
        if self._last is not None and now - self._last < self._every:
            return None
        self._last = now
        return queue_labeller_job(*self._args)
