"""``ReplayBuffer``: the durable, SQL-indexed store of BEV samples that training draws its batches from.

Rows live in the database (SQLite embedded, PostgreSQL to scale out), arrays in the content-addressed blob
store. Sampler state (priorities and their tree, reservoir count, counters) is in the database, so it survives
restarts. The buffer is a facade over components with one job each, split the way TorchRL splits its replay
buffers (storage, writer, sampler):

- ``replay.store``: engine, blob store, writer lock and transactions (the storage every component shares);
- ``replay.logs``: the drive-log records;
- ``replay.writer`` (with ``replay.eviction``): inserting batches under a capacity;
- ``replay.reader`` (with ``replay.sampling``): drawing and fetching batches;
- ``replay.priorities``: prioritized replay's loss -> priority updates;
- ``replay.targets``: pseudo ground truth and re-labelling, rewriting samples in place;
- ``replay.quarantine``: what a corrupt blob does (its samples quarantined, or its pseudo ground truth dropped),
  and releasing repaired samples;
- ``replay.statistics`` and ``replay.maintenance``: stats, check and vacuum.
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import Engine

from perception.sample import BevSample
from replay import maintenance, sampling, statistics
from replay import state as st
from replay.blobs import BlobStore
from replay.config import BufferConfig
from replay.db import make_engine
from replay.eviction import EVICTIONS, Evictor, held
from replay.locking import begin_write
from replay.logs import UPDATABLE_LOG_FIELDS, LogTable, assign_split
from replay.migrate import upgrade
from replay.priorities import PriorityUpdater
from replay.quarantine import ProgressFn, Quarantine
from replay.reader import SampleReader
from replay.records import (
    AddReport,
    BufferStats,
    CheckReport,
    LogRecord,
    QuarantineReport,
    ReleaseReport,
    SampleBatch,
    VacuumReport,
)
from replay.store import Store
from replay.targets import TargetWriter
from replay.writer import INPUT_X_STAR_VERSION, SampleWriter
from storage import LocalStore, ObjectStore

# Names callers import from here (kept where they were before the split).
__all__ = [
    "EVICTIONS",
    "BufferConfig",
    "INPUT_X_STAR_VERSION",
    "UPDATABLE_LOG_FIELDS",
    "ReplayBuffer",
    "assign_split",
]


class ReplayBuffer:
    """The replay buffer over ``url`` (or an engine) and ``blob_dir`` (a folder, or an ``ObjectStore`` such as a
    bucket), with the capacity, eviction, split and priorities of ``config``; migrations run on open.

    One buffer per blob folder: the SQLite writer lock is a file in it (beside the database file when the blobs
    are in a bucket).
    """

    def __init__(
        self,
        url: str | Engine,
        blob_dir: str | Path | ObjectStore,
        config: BufferConfig = BufferConfig(),
        *,
        migrate: bool = True,
    ) -> None:
        self.config = config
        self._owns_engine = isinstance(url, str)
        self.engine = make_engine(url) if isinstance(url, str) else url
        try:
            if migrate:  # False: the caller (a process's composition root) already brought the schema to head
                upgrade(self.engine)
            self.blobs = BlobStore(blob_dir)
            self._store = Store(self.engine, self.blobs, _lock_file(self.engine, blob_dir))
            with self.engine.connect() as conn:
                begin_write(conn)
                st.ensure_keys(conn)
                conn.commit()
        except BaseException:
            self.close()
            raise
        c = config
        self._logs = LogTable(self._store, c.val_fraction, c.seed)
        self._writer = SampleWriter(self._store, Evictor(c.eviction, c.seed), c.capacity_samples, c.capacity_bytes)
        sampler = sampling.SamplerConfig(c.priority_beta, c.recency_half_life)
        self._quarantine = Quarantine(self._store)
        self._reader = SampleReader(self._store, sampler, np.random.default_rng(), self._quarantine)
        self._priorities = PriorityUpdater(self._store, c.priority_alpha, c.priority_eps)
        self._targets = TargetWriter(self._store)

    def close(self) -> None:
        if self._owns_engine:
            self.engine.dispose()

    def __enter__(self) -> ReplayBuffer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- logs ----------------------------------------------------------------------------------------------
    def register_log(
        self,
        sha256: str,
        original_name: str,
        size_bytes: int,
        path: str | None = None,
        world: str | None = None,
        split: str | None = None,
    ) -> LogRecord:
        """The log with these bytes, registered now (status ``queued``) unless it already was.

        ``split`` designates the log's split (an operator's fixed validation drive, say); by default it follows
        from the content hash. Either way it is fixed at registration, so a log's samples never change sides."""
        return self._logs.register(sha256, original_name, size_bytes, path=path, world=world, split=split)

    def log(self, log_id: int) -> LogRecord:
        return self._logs.get(log_id)

    def logs(self, status: str | None = None) -> list[LogRecord]:
        return self._logs.all(status)

    def update_log(self, log_id: int, **fields: Any) -> LogRecord:
        """Set ingestion fields of a log (status, frames, frames_skipped, path_length_m, progress, error, ...)."""
        return self._logs.update(log_id, **fields)

    def frame_indices(self, log_id: int) -> set[int]:
        """Frame indices of the log's samples in the buffer (so an interrupted ingestion can resume)."""
        return self._logs.frame_indices(log_id)

    # ---- inserting -----------------------------------------------------------------------------------------
    def add(self, log_id: int, samples: Sequence[BevSample]) -> list[int]:
        """Insert samples of a log; ids of the given samples now in the buffer (see ``add_report``)."""
        return self.add_report(log_id, samples).ids

    def add_report(self, log_id: int, samples: Sequence[BevSample]) -> AddReport:
        """Insert a batch, all or nothing: validated first, blobs written and fsynced, then one transaction.

        Idempotent: a sample already stored (same arrays, log, frame and time) gives its existing id.
        """
        return self._writer.add(log_id, samples)

    # ---- reading -------------------------------------------------------------------------------------------
    def sample(
        self,
        batch_size: int,
        strategy: str = "uniform",
        split: str = "train",
        rng: np.random.Generator | None = None,
        record: bool = True,
        priority_beta: float | None = None,
    ) -> SampleBatch:
        """Draw a batch (with replacement) from a split; see ``replay.sampling`` for the strategies.

        ``record`` counts the draw in ``times_sampled`` and the counters; holdout scoring passes False, so the
        statistics say how often training used each sample. ``priority_beta`` overrides the buffer's
        importance-sampling exponent for this draw (training anneals it towards 1).
        """
        return self._reader.sample(batch_size, strategy, split, rng=rng, record=record, priority_beta=priority_beta)

    def get(self, ids: Sequence[int], *, skip_quarantined: bool = False) -> SampleBatch:
        """The samples with these ids, in this order (``UnknownSampleError`` for any not in the buffer,
        ``QuarantinedSampleError`` for a quarantined one); ``skip_quarantined`` leaves those out of the batch
        (training and scoring read around them, ``replay.reader``)."""
        return self._reader.get(ids, skip_quarantined=skip_quarantined)

    def quarantine_blob(self, key: str, reason: str) -> int:
        """Treat blob ``key`` as corrupt: the samples whose own blob it is are quarantined (kept for inspection,
        never drawn or read for training), and where it is a pseudo ground truth that is dropped and deleted, so
        regeneration rebuilds it (``replay.quarantine``); returns how many samples were quarantined now. Reads do
        this themselves when a blob fails its sha256."""
        return self._quarantine.corrupt(key, reason).quarantined

    def quarantine_found(self, report: CheckReport) -> QuarantineReport:
        """Handle each bad blob a :meth:`check` found as a read finding it would (:meth:`quarantine_blob`), so that
        an operator need not wait for a read to come across it; the report says what changed."""
        quarantined = dropped = 0
        for key, problem in report.bad_blobs.items():
            outcome = self._quarantine.corrupt(key, f"found by pwm replay check: {problem}")
            quarantined += outcome.quarantined
            dropped += outcome.x_star_dropped
        return QuarantineReport(blobs=len(report.bad_blobs), samples_quarantined=quarantined, x_star_dropped=dropped)

    def release(self, on_progress: ProgressFn | None = None) -> ReleaseReport:
        """Release the quarantined samples whose blob verifies again (repaired by an operator, or a healed object
        store), in one transaction; the others stay quarantined, named in the report with their problem.
        ``on_progress(done, total)`` follows the blobs verified."""
        return self._quarantine.release(on_progress)

    def ids(self, split: str | None = None, log_id: int | None = None) -> list[int]:
        return self._reader.ids(split, log_id)

    def __len__(self) -> int:
        with self.engine.connect() as conn:
            state = st.load(conn)
        return held(state)

    # ---- priorities and pseudo ground truth ---------------------------------------------------------------
    def update_priorities(self, ids: Sequence[int], losses: Sequence[float] | NDArray[np.floating]) -> int:
        """Priority = (|loss| + eps)^alpha for each id still in the buffer; returns how many were updated."""
        return self._priorities.update(ids, losses)

    def set_pseudo_gt(self, sample_id: int, x_star: NDArray[np.floating], version: str) -> None:
        """Attach pseudo ground truth (stage 1's completion) to a sample; it becomes the sample's target."""
        self._targets.set_pseudo_gt(sample_id, x_star, version)

    def stale_ids(self, version: str) -> list[int]:
        """Ids whose pseudo ground truth is missing or from another model version."""
        return self._targets.stale_ids(version)

    def relabel_stale_logs(self, version: str) -> list[int]:
        """Logs holding samples that a road labeller other than ``version`` labelled, or the geometric fallback:
        what a newly promoted labeller re-labels. Samples with the log's own labels are never stale."""
        return self._targets.relabel_stale_logs(version)

    def relabel(self, log_id: int, samples: Sequence[BevSample]) -> int:
        """Replace the states of a log's samples in place with ``samples`` (matched by frame index) labelled
        again: new blobs, label source and labeller version; pseudo ground truth is cleared (it was made from the
        old road, regeneration refills it). Ids, splits, priorities and counters stay. Returns how many rows
        changed; samples whose frame the buffer does not hold are ignored (relabelling never adds samples)."""
        return self._targets.relabel(log_id, samples)

    # ---- statistics and maintenance ------------------------------------------------------------------------
    def stats(self, per_log: bool = True) -> BufferStats:
        """The buffer's statistics; ``per_log=False`` leaves ``per_log`` empty (totals only: cheap at many logs)."""
        c = self.config
        with self._store.snapshot() as conn:
            return statistics.compute(conn, c.capacity_samples, c.capacity_bytes, c.eviction, per_log=per_log)

    def check(self) -> CheckReport:
        """Every row's blobs exist, hash right and decode; counters and slots add up (writer lock held)."""
        with self._store.writer():
            return maintenance.check(self.engine, self.blobs)

    def vacuum(self) -> VacuumReport:
        """Remove orphan blobs and stale temporary files, rebuild the priority trees exactly, VACUUM."""
        started = time.perf_counter()
        with self._store.writer() as conn:
            with self._store.write_txn(conn):
                known = maintenance.referenced_keys(conn)
                # Writer lock held: no writer is between its blob write and its commit, so a temporary file
                # is always a dead writer's leftover.
                sweep = self.blobs.sweep_orphans(known, tmp_grace_s=0.0)
                trees = maintenance.rebuild_trees(conn)
            database = maintenance.vacuum_database(self.engine)
        return maintenance.vacuum_report(sweep, trees, database, started)


def _lock_file(engine: Engine, blob_dir: str | Path | ObjectStore) -> Path:
    """Where SQLite writers take their file lock: in the blob folder as ever, or beside the database file when the
    blobs are in a bucket (a SQLite database is on one host, so its lock is too). PostgreSQL never uses it."""
    if isinstance(blob_dir, str | Path):
        return Path(blob_dir) / ".writer.lock"
    if isinstance(blob_dir, LocalStore):
        return blob_dir.root / ".writer.lock"
    database = engine.url.database if engine.dialect.name == "sqlite" else None
    if database and database != ":memory:":
        return Path(database).with_name(Path(database).name + ".writer.lock")
    return Path(tempfile.gettempdir()) / f"pwm-{os.getpid()}-{id(engine):x}.writer.lock"
