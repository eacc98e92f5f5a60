"""The retention policy: what the data folder and the bucket keep of finished training, so that a service that
fine-tunes a round every few minutes does not fill its disk (settings ``retention``).

Each round leaves a run folder (its resumable checkpoints, with optimizer state) and a published version, on the
training host and, with a bucket, in the store. After every evaluate job (``service.handlers``) a worker:

* removes the run folder of every round whose fine-tune job is done and whose version is registered (a queued,
  running or failed job keeps its own, so a yielded or re-claimed job still resumes), and the run folders of
  ``pwm train`` whose final checkpoint is registered, but the newest one of each preset (``--resume`` continues it);
* removes temporary files and folders unchanged for an hour (``STALE_TEMP_S``): a writer killed mid-write left them;
* prunes the versions nobody needs: of each kind, the retired and rejected versions beyond the ``keep_versions``
  used last (promoted, else registered, most recently); never the promoted one, a shipped base, the best promoted
  world model (the evaluate job's reference), a version a queued or running job names (a candidate awaiting its
  evaluation), stage 1's ``LATEST`` (what its resume reads), nor a candidate or a quarantined version (kept for an
  operator).

Pruning marks the row first (``ModelRegistry.mark_pruned``: from then on the version is refused to every reader and
to a rollback), then deletes the stored copy (manifest first, so no host starts downloading a half-deleted folder)
and the local folder (renamed aside first, so the folder a reader finds is whole or absent). A sweep prunes at most
``MAX_PRUNED_PER_SWEEP`` versions, so a worker back from a long outage is not held up; the next sweep goes on.
"""

from __future__ import annotations

import datetime as dt
import logging
import re
import shutil
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from durable.atomic import TMP_PREFIX
from service.continual import primary_metric
from service.errors import ConflictError, NotFoundError
from service.registry import MODEL_KINDS, PSEUDO_GT, WORLD_MODEL, ModelVersion, is_base, is_pruned

if TYPE_CHECKING:
    from service.runtime import Runtime

log = logging.getLogger(__name__)

MAX_PRUNED_PER_SWEEP = 16
PRUNABLE = ("retired", "rejected")
ASIDE = ".pruning-"  # a local folder renamed for deletion; a crash leaves it for the next sweep
# A checkpoint folder is written in seconds; an hour without a change is a writer that died mid-write.
STALE_TEMP_S = 3600.0
_ROUND_RUN = re.compile(r"round-\d+-job-(\d+)")
_LIVE = ("queued", "running")


@dataclass
class RetentionReport:
    """What one sweep removed: run folders, pruned versions (``kind/version``), stale temporaries and the bytes
    they held locally."""

    runs: list[str] = field(default_factory=list)
    versions: list[str] = field(default_factory=list)
    temporaries: list[str] = field(default_factory=list)
    freed_bytes: int = 0


def folder_bytes(folder: Path) -> int:
    """The bytes of the files below ``folder`` (0 when it does not exist)."""
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) if folder.is_dir() else 0


def best_promoted(versions: Iterable[ModelVersion], exclude: str | None = None) -> ModelVersion | None:
    """The best version ever promoted by its most recent gate score (``latest_gate``, else its own evaluation's),
    rejected, quarantined and pruned ones left out: what an evaluate job compares a candidate with beside the
    current model, so it is kept."""

    def recorded(m: ModelVersion) -> float:
        latest = m.metrics.get("latest_gate")
        own = m.metrics.get("eval", {}).get("gate") if isinstance(m.metrics.get("eval"), dict) else None
        value = primary_metric(latest if isinstance(latest, dict) else own)
        return value if value is not None else float("-inf")

    promoted = [
        m
        for m in versions
        if m.promoted_at is not None
        and m.status not in ("rejected", "quarantined")
        and not is_pruned(m)
        and m.version != exclude
    ]
    return max(promoted, key=recorded) if promoted else None


def apply_retention(rt: Runtime) -> RetentionReport:
    """One sweep of the policy over this host's checkpoint folder, the registry and the store (see the module)."""
    report = RetentionReport()
    if not rt.settings.retention.enabled:
        return report
    root = rt.settings.checkpoint_dir
    for aside in (p for kind in MODEL_KINDS for p in (root / kind).glob(ASIDE + "*")):
        _remove(aside, report)
    _remove_stale_temporaries(root, report)
    _remove_finished_runs(rt, report)
    _prune_versions(rt, report)
    if report.runs or report.versions:
        log.info(
            "retention: removed %d run folders, pruned %d versions (%s), freed %.1f MB",
            len(report.runs),
            len(report.versions),
            ", ".join(report.versions) or "none",
            report.freed_bytes / 1e6,
        )
    return report


def _remove(folder: Path, report: RetentionReport) -> None:
    """Delete ``folder``: renamed aside first, so a crash mid-way never leaves a partial folder under its name."""
    size = folder_bytes(folder)
    aside = folder if folder.name.startswith(ASIDE) else folder.with_name(ASIDE + folder.name)
    if aside != folder:
        folder.rename(aside)
    shutil.rmtree(aside, ignore_errors=True)
    report.freed_bytes += size


def _newest_change(entry: Path) -> float:
    times = [entry.lstat().st_mtime]
    if entry.is_dir():
        times += [p.lstat().st_mtime for p in entry.rglob("*")]
    return max(times)


def _remove_stale_temporaries(root: Path, report: RetentionReport, now: float | None = None) -> None:
    """Temporary files and folders (``durable.atomic.TMP_PREFIX``) under ``root`` unchanged for
    ``STALE_TEMP_S``: what a writer killed mid-write left (a SIGKILLed worker's half-written checkpoint folder, up
    to a whole checkpoint's size). A live write changes its temporary every few seconds."""
    cutoff = (time.time() if now is None else now) - STALE_TEMP_S
    for entry in sorted(root.rglob(TMP_PREFIX + "*")) if root.is_dir() else []:
        try:
            if _newest_change(entry) >= cutoff:
                continue
            size = folder_bytes(entry) if entry.is_dir() else entry.lstat().st_size
            if entry.is_dir():
                shutil.rmtree(entry)
            else:
                entry.unlink()
        except FileNotFoundError:  # inside one removed before, or its writer finished meanwhile
            continue
        report.freed_bytes += size
        report.temporaries.append(str(entry))
        log.info("retention: removed a stale temporary %s (%.1f MB)", entry, size / 1e6)


def _registered(rt: Runtime, version: object) -> bool:
    if not isinstance(version, str):
        return False
    try:
        rt.registry.get(version, WORLD_MODEL, local=False)
    except NotFoundError:
        return False
    return True


def _remove_finished_runs(rt: Runtime, report: RetentionReport) -> None:
    from service.training import RUNS, world_model_root

    root = world_model_root(rt.settings)
    rounds = sorted((root / "rounds").iterdir()) if (root / "rounds").is_dir() else []
    for run in rounds:
        match = _ROUND_RUN.fullmatch(run.name)
        if match is None or not run.is_dir():
            continue
        try:
            job = rt.queue.get(int(match.group(1)))
        except NotFoundError:
            continue  # not this queue's job: left alone
        if job.status == "done" and _registered(rt, (job.result or {}).get("version")):
            _remove(run, report)
            report.runs.append(str(run))
    runs = [r for r in (root / RUNS).iterdir() if r.is_dir()] if (root / RUNS).is_dir() else []
    for run in _finished_train_runs(rt, runs):
        _remove(run, report)
        report.runs.append(str(run))


def _finished_train_runs(rt: Runtime, runs: list[Path]) -> list[Path]:
    """The ``pwm train`` run folders whose final checkpoint is registered, less the newest of each preset."""
    from worldmodel.checkpoint import latest_checkpoint, read_checkpoint
    from worldmodel.errors import CheckpointError

    newest: dict[str, Path] = {}
    finished: list[Path] = []
    for run in sorted(runs, key=lambda r: r.stat().st_mtime_ns):
        preset = run.name.rsplit("-", 1)[0]
        newest[preset] = run
        try:
            latest = latest_checkpoint(run)
            version = read_checkpoint(latest).version if latest is not None else None
        except CheckpointError:
            continue  # damaged or being written: not ours to judge
        if _registered(rt, version):
            finished.append(run)
    keep = set(newest.values())
    return [run for run in finished if run not in keep]


def _protected(rt: Runtime, kind: str, versions: list[ModelVersion]) -> set[str]:
    """The versions of ``kind`` that stay whatever their age (see the module)."""
    keep = {v.version for v in versions if v.status not in PRUNABLE or is_base(v.metrics)}
    if kind == WORLD_MODEL and (best := best_promoted(versions)) is not None:
        keep.add(best.version)
    for status in _LIVE:
        for job in rt.queue.list(status=status, limit=1000):
            keep.update(str(job.payload[k]) for k in ("version", "parent") if job.payload.get(k) is not None)
    if kind == PSEUDO_GT:
        from worldmodel.pseudo_gt.checkpoint import LATEST

        latest = rt.settings.checkpoint_dir / kind / LATEST
        if latest.is_file():
            keep.add(latest.read_text().strip())
    return keep


def _prune_versions(rt: Runtime, report: RetentionReport) -> None:
    budget = MAX_PRUNED_PER_SWEEP
    for kind in MODEL_KINDS:
        versions = rt.registry.list(kind)
        keep = _protected(rt, kind, versions)
        old = sorted(
            (v for v in versions if v.status in PRUNABLE and not is_pruned(v) and v.version not in keep),
            key=_last_used,
            reverse=True,
        )
        for version in old[rt.settings.retention.keep_versions :][:budget]:
            if _prune(rt, version, report):
                budget -= 1


def _last_used(version: ModelVersion) -> tuple[dt.datetime, int]:
    """When ``version`` last mattered: its latest promotion, else its registration; the newest are kept."""
    stamps = [t for t in (version.promoted_at, version.created_at) if t is not None]
    return (max(stamps) if stamps else dt.datetime.min, version.id)


def _prune(rt: Runtime, version: ModelVersion, report: RetentionReport) -> bool:
    """Mark ``version`` pruned, then delete its stored copy and its local folders; False when it was promoted
    meanwhile (a rollback won the race, and it stays)."""
    root = rt.settings.checkpoint_dir.resolve()
    found = (p.resolve() for p in (rt.settings.checkpoint_dir / version.kind / version.version, Path(version.path)))
    # Only folders inside the checkpoint folder are this policy's: a registered path elsewhere is the user's.
    local = {p for p in found if p.is_dir() and p.is_relative_to(root) and p != root}
    try:
        rt.registry.mark_pruned(version.version, version.kind, sum(folder_bytes(p) for p in local))
    except ConflictError:
        return False
    if rt.registry.folders is not None:
        rt.registry.folders.delete(version.kind, version.version)
    for folder in local:
        _remove(folder, report)
    report.versions.append(f"{version.kind}/{version.version}")
    return True
