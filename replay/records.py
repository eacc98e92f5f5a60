"""The values the buffer hands out: log records, sample batches, statistics and maintenance reports."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict

from perception.sample import SampleMeta

SPLITS = ("train", "val")
LOG_STATUSES = ("queued", "ingesting", "ok", "partial", "too_short", "refused", "failed")


class LogRecord(BaseModel):
    """One drive log as the buffer knows it (``samples`` is how many of its samples the buffer holds now)."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    sha256: str
    original_name: str
    path: str | None
    size_bytes: int
    status: str
    split: str
    world: str | None
    frames: int
    frames_skipped: int
    samples: int
    path_length_m: float
    progress: float
    error: str | None
    info: dict[str, Any]
    created_at: dt.datetime
    updated_at: dt.datetime


@dataclass
class SampleBatch:
    """Stacked samples: states are float32 (B, 6, H, W); ``x_target`` is x_star where present, else x_full.

    ``weights`` are importance weights (prioritized sampling; max 1) or ones.
    """

    ids: list[int]
    x_past: NDArray[np.float32]
    x_full: NDArray[np.float32]
    x_target: NDArray[np.float32]
    weights: NDArray[np.float32]
    log_ids: list[int]
    trajectories: list[NDArray[np.float32]] = field(default_factory=list)
    metas: list[SampleMeta] = field(default_factory=list)
    has_x_star: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))

    def __len__(self) -> int:
        return len(self.ids)


@dataclass(frozen=True)
class AddReport:
    """What one ``add`` did. ``ids`` are the given samples now in the buffer, in input order (duplicates give
    the existing id; samples the reservoir dropped, or that capacity evicted within the same call, are absent)."""

    ids: list[int]
    inserted: int
    duplicates: int
    dropped: int
    evicted: int


class SplitStats(BaseModel):
    samples: int
    logs: int
    bytes: int


class LogStats(BaseModel):
    log_id: int
    sha256: str
    original_name: str
    split: str
    status: str
    samples: int
    bytes: int


class Histogram(BaseModel):
    """Counts of samples per bin of observed fraction; ``edges`` has one more entry than ``counts``."""

    edges: list[float]
    past: list[int]
    full: list[int]


class PseudoGtStats(BaseModel):
    versions: dict[str, int]  # pseudo-GT model version -> samples carrying it
    with_x_star: int
    without_x_star: int
    coverage: float  # share of samples that carry any pseudo ground truth


class LabelSourceStats(BaseModel):
    """Samples labelled one way: ``labels`` (the log's own), ``learned`` (a road-labeller version), ``geometric``."""

    source: str
    labeller_version: str | None
    samples: int
    per_split: dict[str, int]


class BufferStats(BaseModel):
    samples: int
    logs: int
    logs_by_status: dict[str, int]
    bytes: int  # blob bytes referenced by rows (samples + pseudo ground truth): the buffer's disk footprint
    sample_bytes: int
    x_star_bytes: int
    mean_bytes_per_sample: float | None
    grid_size: int | None
    per_split: dict[str, SplitStats]
    per_log: list[LogStats]
    observed: Histogram
    pseudo_gt: PseudoGtStats
    label_sources: list[LabelSourceStats]  # the buffer broken down by what labelled its road
    priority_min: float | None
    priority_max: float | None
    priority_mean: float | None
    times_sampled_total: int
    never_sampled: int
    quarantined: int  # samples whose blob failed its sha256: kept for inspection, never drawn (replay.reader)
    counters: dict[str, int]  # inserted, duplicates, evicted, dropped, sampled, sample_calls, reservoir_seen
    capacity_samples: int | None
    capacity_bytes: int | None
    eviction: str
    oldest_age_s: float | None
    newest_age_s: float | None
    seconds: float  # how long computing these statistics took


class CheckReport(BaseModel):
    ok: bool
    rows_checked: int
    blobs_checked: int
    problems: list[str]
    orphan_blobs: int  # blob files no row names (left by a crash or a race; vacuum removes them)
    seconds: float
    # Samples quarantined by a read whose blob failed its sha256, and why: known and read around, so no problem.
    quarantined: list[str] = []
    # Blobs a sound row names that are missing or fail their sha256 or decoding (key -> what is wrong): what
    # ``ReplayBuffer.quarantine_found`` acts on.
    bad_blobs: dict[str, str] = {}


class QuarantineReport(BaseModel):
    """What handling the bad blobs a check found did, as a read finding them would have."""

    blobs: int  # bad blobs handled
    samples_quarantined: int  # samples whose own blob it was: kept, never drawn, until ``release``
    x_star_dropped: int  # samples whose pseudo ground truth it was: stale, the next regeneration rebuilds it


class ReleaseReport(BaseModel):
    """What ``release`` did: quarantined samples whose blob verifies again are released, the rest named."""

    ok: bool  # no sample left quarantined
    quarantined: int  # samples quarantined before
    blobs_checked: int
    released: list[int]
    x_star_dropped: list[int]  # released samples whose pseudo ground truth did not verify: stale, regenerated
    remaining: list[str]  # "sample ID: blob KEY PROBLEM" for each sample still quarantined
    seconds: float


class VacuumReport(BaseModel):
    orphans_removed: int
    orphan_bytes: int
    temp_files_removed: int
    blobs_kept: int
    priority_trees_rebuilt: int
    database: str  # what the database did: "VACUUM" (SQLite) or "VACUUM ANALYZE" (PostgreSQL)
    seconds: float
