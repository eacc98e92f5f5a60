"""``ReplayBuffer``: the durable, SQL-indexed store of BEV samples that training draws its batches from.

Rows live in the database (SQLite embedded, PostgreSQL to scale out), arrays in the content-addressed blob
store. An insert writes its blobs (fsynced, renamed) before the row that names them commits, all under the
writer lock, so a crash at any moment leaves at most orphan blobs (swept by ``vacuum``), never a row without its
blob. Sampler state (priorities and their tree, reservoir count, counters) is in the database, so it survives
restarts. See ``replay.sampling`` for the strategies and ``replay.slots`` for the dense-slot layout they use.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import os
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar, cast

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import Connection, Engine, Table, bindparam, func, insert, or_, select, update
from sqlalchemy.exc import DBAPIError, IntegrityError

from perception.sample import BevSample, SampleMeta
from replay import codec, maintenance, sampling, slots, statistics, sumtree
from replay import state as st
from replay.blobs import BlobStore, blob_key
from replay.db import make_engine
from replay.errors import (
    BlobError,
    CapacityError,
    EmptyBufferError,
    InvalidFieldError,
    UnknownLogError,
    UnknownSampleError,
)
from replay.locking import begin_snapshot, begin_write, writer_lock
from replay.migrate import upgrade
from replay.records import (
    LOG_STATUSES,
    SPLITS,
    AddReport,
    BufferStats,
    CheckReport,
    LogRecord,
    SampleBatch,
    VacuumReport,
)
from replay.schema import LogRow, SampleRow, utcnow
from replay.validation import check_batch, check_losses, check_state

log = logging.getLogger(__name__)

_S = cast(Table, SampleRow.__table__)
_L = cast(Table, LogRow.__table__)
_T = TypeVar("_T")
_R = TypeVar("_R")
EVICTIONS = ("fifo", "reservoir")
UPDATABLE_LOG_FIELDS: dict[str, type | tuple[type, ...]] = {
    "status": str,
    "frames": int,
    "frames_skipped": int,
    "path_length_m": float,
    "progress": float,
    "error": (str, type(None)),
    "info": dict,
    "world": (str, type(None)),
    "path": (str, type(None)),
}
INPUT_X_STAR_VERSION = "input"  # the version of an x_star that came with the sample
_CHUNK = 500  # ids per IN (...) list, below every driver's parameter limit
_SAMPLE_ATTEMPTS = 5
_ROW_COLUMNS = (
    _S.c.id,
    _S.c.log_id,
    _S.c.frame_index,
    _S.c.timestamp_ns,
    _S.c.pose_x,
    _S.c.pose_y,
    _S.c.pose_yaw,
    _S.c.grid_size,
    _S.c.labels_source,
    _S.c.labeller_version,
    _S.c.odometry,
    _S.c.blob_key,
    _S.c.x_star_key,
    _L.c.original_name,
)


def assign_split(sha256: str, val_fraction: float, seed: int) -> str:
    """The split of a log: a pure function of its bytes' hash and the seed, so it never changes."""
    digest = hashlib.sha256(f"pwm-split:{seed}:{sha256}".encode()).digest()
    return "val" if int.from_bytes(digest[:8], "big") / 2**64 < val_fraction else "train"


_CODEC_THREADS = max(1, min(4, os.cpu_count() or 1))


def _parallel(fn: Callable[[_T], _R], items: Sequence[_T]) -> list[_R]:
    """Map over a few threads: the codec (numpy, zstd) and fsync release the GIL, so encoding or decoding a
    batch overlaps across cores. Small batches stay on the calling thread."""
    if len(items) < 4 or _CODEC_THREADS == 1:
        return [fn(item) for item in items]
    with ThreadPoolExecutor(max_workers=_CODEC_THREADS) as pool:
        return list(pool.map(fn, items))


def _chunks(values: Sequence[Any]) -> Iterator[Sequence[Any]]:
    for start in range(0, len(values), _CHUNK):
        yield values[start : start + _CHUNK]


class _Pending:
    """One incoming sample between validation and its row: encoded blobs, hash and the reservoir's decision."""

    __slots__ = ("sample", "blob", "key", "content_hash", "x_star", "x_star_key", "accept", "rng", "nbytes")

    def __init__(self, sample: BevSample, log_id: int) -> None:
        self.sample = sample
        self.blob = codec.encode_sample(sample.x_past, sample.x_full, np.asarray(sample.trajectory, np.float32))
        self.key = blob_key(self.blob)
        meta = sample.meta
        # Arrays plus where they come from: identical arrays at another frame are another sample.
        ident = f"{self.key}:{log_id}:{int(meta.frame_index)}:{int(meta.timestamp_ns)}"
        self.content_hash = hashlib.sha256(ident.encode()).hexdigest()
        self.x_star = codec.encode_x_star(sample.x_star) if sample.x_star is not None else None
        self.x_star_key = blob_key(self.x_star) if self.x_star is not None else None
        self.nbytes = len(self.blob) + (len(self.x_star) if self.x_star is not None else 0)
        self.accept = True
        self.rng: np.random.Generator | None = None


class ReplayBuffer:
    """The replay buffer over ``url`` (or an engine) and ``blob_dir``; migrations run on open.

    Capacity counts samples (``capacity_samples``) and/or blob bytes on disk (``capacity_bytes``). ``fifo``
    evicts the oldest insertions; ``reservoir`` keeps a uniform sample of everything ever offered (Algorithm R,
    its random choices derived from ``seed`` and the offer count so they are reproducible across restarts).
    One buffer per blob folder: the SQLite writer lock is a file in it.
    """

    def __init__(
        self,
        url: str | Engine,
        blob_dir: str | Path,
        capacity_samples: int | None = None,
        capacity_bytes: int | None = None,
        eviction: str = "fifo",
        val_fraction: float = 0.2,
        seed: int = 0,
        priority_alpha: float = 0.6,
        priority_beta: float = 0.4,
        priority_eps: float = 1e-3,
        recency_half_life: float = 0.25,
    ) -> None:
        if capacity_samples is not None and capacity_samples < 1:
            raise CapacityError(f"capacity_samples must be at least 1, got {capacity_samples}")
        if capacity_bytes is not None and capacity_bytes < 1:
            raise CapacityError(f"capacity_bytes must be at least 1, got {capacity_bytes}")
        if eviction not in EVICTIONS:
            raise CapacityError(f"eviction must be one of {EVICTIONS}, got {eviction!r}")
        if not 0.0 <= val_fraction < 1.0:
            raise InvalidFieldError(f"val_fraction must lie in [0, 1), got {val_fraction}")
        self.capacity_samples = capacity_samples
        self.capacity_bytes = capacity_bytes
        self.eviction = eviction
        self.val_fraction = val_fraction
        self.seed = seed
        self.priority_alpha = priority_alpha
        self.priority_eps = priority_eps
        self.sampler_config = sampling.SamplerConfig(priority_beta, recency_half_life)
        self._owns_engine = isinstance(url, str)
        self.engine = make_engine(url) if isinstance(url, str) else url
        try:
            upgrade(self.engine)
            self.blobs = BlobStore(Path(blob_dir))
            self._lock_file = Path(blob_dir) / ".writer.lock"
            with self.engine.connect() as conn:
                begin_write(conn)
                st.ensure_keys(conn)
                conn.commit()
        except BaseException:
            self.close()
            raise
        self._rng = np.random.default_rng()

    @classmethod
    def open(cls, url: str | Engine, blob_dir: str | Path, **kwargs: Any) -> ReplayBuffer:
        """Same as the constructor (kept for callers that prefer a named opener)."""
        return cls(url, blob_dir, **kwargs)

    def close(self) -> None:
        if self._owns_engine:
            self.engine.dispose()

    def __enter__(self) -> ReplayBuffer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- transactions --------------------------------------------------------------------------------------
    @contextmanager
    def _writer(self) -> Iterator[Connection]:
        """A connection holding the writer lock (see ``replay.locking``)."""
        with self.engine.connect() as conn, writer_lock(conn, self._lock_file):
            yield conn

    @contextmanager
    def _write_txn(self, conn: Connection) -> Iterator[Connection]:
        if conn.in_transaction():
            conn.rollback()
        begin_write(conn)
        try:
            yield conn
            conn.commit()
        except BaseException:
            conn.rollback()
            raise

    @contextmanager
    def _snapshot(self) -> Iterator[Connection]:
        with self.engine.connect() as conn:
            begin_snapshot(conn)
            try:
                yield conn
            finally:
                conn.rollback()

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
        if split is not None and split not in ("train", "val"):
            raise InvalidFieldError(f"split must be 'train' or 'val', got {split!r}")
        sha256 = str(sha256).lower()
        if len(sha256) != 64 or any(c not in "0123456789abcdef" for c in sha256):
            raise InvalidFieldError("sha256 must be 64 hexadecimal digits")
        if size_bytes < 0:
            raise InvalidFieldError(f"size_bytes must not be negative, got {size_bytes}")
        existing = self.find_log(sha256)
        if existing is not None:
            return existing
        now = utcnow()
        values: dict[str, Any] = {
            "sha256": sha256,
            "original_name": str(original_name)[:512],
            "path": path,
            "size_bytes": int(size_bytes),
            "status": "queued",
            "split": split or assign_split(sha256, self.val_fraction, self.seed),
            "world": world,
            "frames": 0,
            "frames_skipped": 0,
            "samples": 0,
            "path_length_m": 0.0,
            "progress": 0.0,
            "error": None,
            "info": {},
            "created_at": now,
            "updated_at": now,
        }
        try:
            with self.engine.connect() as conn, self._write_txn(conn):
                conn.execute(insert(_L).values(**values))
        except IntegrityError:
            pass  # registered by another process at the same moment: theirs is the record
        record = self.find_log(sha256)
        if record is None:  # pragma: no cover - the insert or the concurrent one committed
            raise UnknownLogError(f"log {sha256[:12]} vanished while registering")
        log.info("registered log %d (%s, split %s)", record.id, record.original_name, record.split)
        return record

    def find_log(self, sha256: str) -> LogRecord | None:
        with self.engine.connect() as conn:
            row = conn.execute(select(_L).where(_L.c.sha256 == sha256.lower())).one_or_none()
        return LogRecord.model_validate(dict(row._mapping)) if row is not None else None

    def log(self, log_id: int) -> LogRecord:
        with self.engine.connect() as conn:
            row = conn.execute(select(_L).where(_L.c.id == log_id)).one_or_none()
        if row is None:
            raise UnknownLogError(f"no log with id {log_id}")
        return LogRecord.model_validate(dict(row._mapping))

    def logs(self, status: str | None = None) -> list[LogRecord]:
        stmt = select(_L).order_by(_L.c.id)
        if status is not None:
            stmt = stmt.where(_L.c.status == status)
        with self.engine.connect() as conn:
            return [LogRecord.model_validate(dict(r._mapping)) for r in conn.execute(stmt)]

    def update_log(self, log_id: int, **fields: Any) -> LogRecord:
        """Set ingestion fields of a log (status, frames, frames_skipped, path_length_m, progress, error, ...)."""
        for name, value in fields.items():
            kind = UPDATABLE_LOG_FIELDS.get(name)
            if kind is None:
                raise InvalidFieldError(f"log field {name!r} cannot be set; settable: {sorted(UPDATABLE_LOG_FIELDS)}")
            if kind is float and isinstance(value, int):
                value = float(value)
            if not isinstance(value, kind) or isinstance(value, bool):
                raise InvalidFieldError(f"log field {name!r} cannot take {value!r}")
            if isinstance(value, float) and not np.isfinite(value):
                raise InvalidFieldError(f"log field {name!r} must be finite")
            fields[name] = value
        if "status" in fields and fields["status"] not in LOG_STATUSES:
            raise InvalidFieldError(f"log status must be one of {LOG_STATUSES}, got {fields['status']!r}")
        if fields:
            with self.engine.connect() as conn, self._write_txn(conn):
                done = conn.execute(update(_L).where(_L.c.id == log_id).values(**fields, updated_at=utcnow()))
                if done.rowcount == 0:
                    raise UnknownLogError(f"no log with id {log_id}")
        return self.log(log_id)

    def frame_indices(self, log_id: int) -> set[int]:
        """Frame indices of the log's samples in the buffer (so an interrupted ingestion can resume)."""
        with self.engine.connect() as conn:
            return {int(i) for i in conn.execute(select(_S.c.frame_index).where(_S.c.log_id == log_id)).scalars()}

    # ---- inserting -----------------------------------------------------------------------------------------
    def add(self, log_id: int, samples: Sequence[BevSample]) -> list[int]:
        """Insert samples of a log; ids of the given samples now in the buffer (see ``add_report``)."""
        return self.add_report(log_id, samples).ids

    def add_report(self, log_id: int, samples: Sequence[BevSample]) -> AddReport:
        """Insert a batch, all or nothing: validated first, blobs written and fsynced, then one transaction.

        Idempotent: a sample already stored (same arrays, log, frame and time) gives its existing id.
        """
        batch = list(samples)
        if not batch:
            return AddReport([], 0, 0, 0, 0)
        with self._writer() as conn:
            state = st.load(conn)
            grid = check_batch(batch, state[st.GRID_SIZE] or None)
            log_row = conn.execute(select(_L.c.split).where(_L.c.id == log_id)).one_or_none()
            if log_row is None:
                raise UnknownLogError(f"no log with id {log_id}")
            pending = _parallel(lambda s: _Pending(s, log_id), batch)
            if self.capacity_bytes is not None:
                biggest = max(p.nbytes for p in pending)
                if biggest > self.capacity_bytes:
                    raise CapacityError(f"a sample of {biggest} bytes cannot fit capacity_bytes={self.capacity_bytes}")
            existing = self._existing(conn, [p.content_hash for p in pending])
            conn.rollback()
            fresh = self._plan(pending, existing, state)
            to_write = [p.blob for p in fresh if p.accept]
            to_write += [p.x_star for p in fresh if p.accept and p.x_star is not None]
            self.blobs.put_many(to_write)
            with self._write_txn(conn):
                report, freed = self._apply(conn, log_id, str(log_row.split), int(grid or 0), pending, existing)
            self._delete_unreferenced(conn, freed)
        log.debug("add to log %d: %s", log_id, report)
        return report

    def _existing(self, conn: Connection, hashes: list[str]) -> dict[str, int]:
        found: dict[str, int] = {}
        for chunk in _chunks(sorted(set(hashes))):
            rows = conn.execute(select(_S.c.content_hash, _S.c.id).where(_S.c.content_hash.in_(chunk)))
            found.update({str(h): int(i) for h, i in rows})
        return found

    def _plan(self, pending: list[_Pending], existing: dict[str, int], state: dict[str, int]) -> list[_Pending]:
        """Decide which new samples the reservoir takes (all of them under FIFO); returns the new ones."""
        seen_hashes: set[str] = set()
        fresh = []
        held = state[st.size_key("train")] + state[st.size_key("val")]
        offered = state[st.RESERVOIR_SEEN]
        cap = self.capacity_samples
        for p in pending:
            if p.content_hash in existing or p.content_hash in seen_hashes:
                continue
            seen_hashes.add(p.content_hash)
            fresh.append(p)
            offered += 1
            p.rng = np.random.default_rng([self.seed, offered])
            if self.eviction == "reservoir" and cap is not None and held >= cap:
                # Algorithm R: the i-th offer replaces a uniform victim with probability cap / i.
                p.accept = int(p.rng.integers(0, offered)) < cap
            held = held + 1 if cap is None else min(cap, held + 1)
        return fresh

    def _apply(
        self,
        conn: Connection,
        log_id: int,
        split: str,
        grid: int,
        pending: list[_Pending],
        existing: dict[str, int],
    ) -> tuple[AddReport, list[str]]:
        state = st.load(conn)
        log_samples = slots.log_sizes(conn, {log_id})
        max_priority = conn.execute(select(func.max(_S.c.priority)).where(_S.c.split == split)).scalar_one()
        priority = float(max_priority) if max_priority is not None else 1.0  # new samples: sampled soon (PER)
        ids: dict[str, int] = dict(existing)
        evicted_ids: set[int] = set()
        freed: list[str] = []
        inserted = duplicates = dropped = offered = 0
        handled: set[str] = set()
        now = utcnow()
        for p in pending:
            if p.content_hash in handled or p.content_hash in existing:
                duplicates += 1
                continue
            handled.add(p.content_hash)
            offered += 1
            if not p.accept:
                dropped += 1
                continue
            if self.capacity_samples is not None and self._held(state) >= self.capacity_samples:
                self._evict_one(conn, state, log_samples, p.rng, evicted_ids, freed)
            meta = p.sample.meta
            observed_past = p.sample.observed_fraction("past")
            observed_full = p.sample.observed_fraction("full")
            values = {
                "log_id": log_id,
                "content_hash": p.content_hash,
                "frame_index": int(meta.frame_index),
                "timestamp_ns": int(meta.timestamp_ns),
                "pose_x": float(meta.pose_xy_yaw[0]),
                "pose_y": float(meta.pose_xy_yaw[1]),
                "pose_yaw": float(meta.pose_xy_yaw[2]),
                "split": split,
                "grid_size": grid,
                "observed_past": observed_past,
                "observed_full": observed_full,
                "observed_past_bin": statistics.observed_bin(observed_past),
                "observed_full_bin": statistics.observed_bin(observed_full),
                "labels_source": str(meta.labels_source)[:16],
                "labeller_version": meta.labeller_version,
                "odometry": str(meta.odometry)[:16],
                "extras": {k: float(v) for k, v in p.sample.extras.items()},
                "blob_key": p.key,
                "blob_bytes": len(p.blob),
                "x_star_key": p.x_star_key,
                "x_star_bytes": len(p.x_star) if p.x_star is not None else 0,
                "pseudo_gt_version": INPUT_X_STAR_VERSION if p.x_star is not None else None,
                "priority": priority,
                "times_sampled": 0,
                "created_at": now,
            }
            ids[p.content_hash] = slots.insert_row(conn, values, state, log_samples)
            inserted += 1
        if self.capacity_bytes is not None:
            while state[st.BYTES] > self.capacity_bytes and self._held(state) > 0:
                self._evict_one(conn, state, log_samples, None, evicted_ids, freed)
        state["inserted"] += inserted
        state["duplicates"] += duplicates
        state["dropped"] += dropped
        state[st.RESERVOIR_SEEN] += offered
        if grid:
            state[st.GRID_SIZE] = grid
        st.write(
            conn,
            state,
            (
                st.SEQ,
                st.BYTES,
                st.GRID_SIZE,
                st.RESERVOIR_SEEN,
                "inserted",
                "duplicates",
                "dropped",
                "evicted",
                *(st.size_key(s) for s in SPLITS),
            ),
        )
        slots.write_log_sizes(conn, log_samples)
        result = [ids[p.content_hash] for p in pending if p.content_hash in ids]
        result = [i for i in result if i not in evicted_ids]
        return AddReport(result, inserted, duplicates, dropped, len(evicted_ids)), freed

    @staticmethod
    def _held(state: dict[str, int]) -> int:
        return sum(state[st.size_key(s)] for s in SPLITS)

    def _evict_one(
        self,
        conn: Connection,
        state: dict[str, int],
        log_samples: dict[int, int],
        rng: np.random.Generator | None,
        evicted_ids: set[int],
        freed: list[str],
    ) -> None:
        if self.eviction == "fifo":
            row = conn.execute(select(*slots.VICTIM_COLUMNS).order_by(_S.c.seq).limit(1)).one()
        else:
            rng = rng if rng is not None else np.random.default_rng([self.seed, state[st.SEQ], state["evicted"]])
            r = int(rng.integers(0, self._held(state)))
            n_train = state[st.size_key("train")]
            split, slot = ("train", r) if r < n_train else ("val", r - n_train)
            row = conn.execute(select(*slots.VICTIM_COLUMNS).where(_S.c.split == split, _S.c.slot == slot)).one()
        victim = slots.victim_from_row(row)
        slots.remove_row(conn, victim, state, log_samples)
        evicted_ids.add(victim.id)
        freed.append(victim.blob_key)
        if victim.x_star_key is not None:
            freed.append(victim.x_star_key)

    def _delete_unreferenced(self, conn: Connection, keys: Iterable[str]) -> None:
        """Delete blob files no row names any more (writer lock held, after the commit that dropped them)."""
        wanted = sorted(set(keys))
        if not wanted:
            return
        still: set[str] = set()
        for chunk in _chunks(wanted):
            still.update(conn.execute(select(_S.c.blob_key).where(_S.c.blob_key.in_(chunk))).scalars())
            still.update(conn.execute(select(_S.c.x_star_key).where(_S.c.x_star_key.in_(chunk))).scalars())
        conn.rollback()
        for key in wanted:
            if key not in still:
                self.blobs.delete(key)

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
        draw_fn = sampling.strategy(strategy)
        if batch_size < 1:
            raise InvalidFieldError(f"batch_size must be at least 1, got {batch_size}")
        if split not in SPLITS:
            raise InvalidFieldError(f"split must be one of {SPLITS}, got {split!r}")
        generator = rng if rng is not None else self._rng
        config = self.sampler_config
        if priority_beta is not None:
            if not 0.0 <= priority_beta <= 1.0:
                raise InvalidFieldError(f"priority_beta must be in [0, 1], got {priority_beta}")
            config = dataclasses.replace(config, priority_beta=priority_beta)
        for attempt in range(_SAMPLE_ATTEMPTS):
            with self._snapshot() as conn:
                n = st.load(conn)[st.size_key(split)]
                if n == 0:
                    raise EmptyBufferError(f"the {split} split of the buffer is empty")
                draw = draw_fn(conn, split, n, batch_size, generator, config)
                rows = self._rows(conn, draw.ids)
            try:
                batch = self._assemble(draw.ids, rows, draw.weights)
            except BlobError:
                # A concurrent eviction removed a drawn sample after our snapshot: draw again.
                if attempt == _SAMPLE_ATTEMPTS - 1:
                    raise
                continue
            if record:
                self._record_sampling(draw.ids)
            return batch
        raise AssertionError("unreachable")  # pragma: no cover

    def get(self, ids: Sequence[int]) -> SampleBatch:
        """The samples with these ids, in this order (``UnknownSampleError`` for any not in the buffer)."""
        wanted = [int(i) for i in ids]
        if not wanted:
            raise InvalidFieldError("get needs at least one id")
        with self._snapshot() as conn:
            rows = self._rows(conn, wanted)
        missing = sorted(set(wanted) - rows.keys())
        if missing:
            raise UnknownSampleError(f"samples not in the buffer: {missing[:10]}")
        return self._assemble(wanted, rows, np.ones(len(wanted), dtype=np.float32))

    def _rows(self, conn: Connection, ids: Sequence[int]) -> dict[int, Any]:
        rows: dict[int, Any] = {}
        unique = sorted(set(ids))
        for chunk in _chunks(unique):
            stmt = select(*_ROW_COLUMNS).join(_L, _L.c.id == _S.c.log_id).where(_S.c.id.in_(chunk))
            rows.update({int(r.id): r for r in conn.execute(stmt)})
        return rows

    def _assemble(self, ids: list[int], rows: dict[int, Any], weights: NDArray[np.float32]) -> SampleBatch:
        size = int(rows[ids[0]].grid_size)
        shape = (len(ids), 6, size, size)
        x_past = np.empty(shape, dtype=np.float32)
        x_full = np.empty(shape, dtype=np.float32)
        x_target = np.empty(shape, dtype=np.float32)
        has_star = np.zeros(len(ids), dtype=bool)
        trajectories: list[NDArray[np.float32]] = []
        metas: list[SampleMeta] = []
        first: dict[int, int] = {}
        for b, sample_id in enumerate(ids):
            first.setdefault(sample_id, b)

        def decode(b: int) -> NDArray[np.float32]:
            row = rows[ids[b]]
            arrays = self.blobs.load(row.blob_key, {"x_past": x_past[b], "x_full": x_full[b]})
            if row.x_star_key is not None:
                self.blobs.load(row.x_star_key, {"x_star": x_target[b]})
                has_star[b] = True
            else:
                x_target[b] = x_full[b]
            return arrays["trajectory"]

        decoded = dict(zip(first.values(), _parallel(decode, list(first.values())), strict=True))
        for b, sample_id in enumerate(ids):
            a = first[sample_id]
            if a != b:  # drawn twice: copy instead of decoding again
                x_past[b], x_full[b], x_target[b] = x_past[a], x_full[a], x_target[a]
                has_star[b] = has_star[a]
            trajectories.append(decoded[a])
            row = rows[sample_id]
            metas.append(
                SampleMeta(
                    log_name=row.original_name,
                    frame_index=int(row.frame_index),
                    timestamp_ns=int(row.timestamp_ns),
                    pose_xy_yaw=(float(row.pose_x), float(row.pose_y), float(row.pose_yaw)),
                    labels_source=row.labels_source,
                    odometry=row.odometry,
                    labeller_version=row.labeller_version,
                )
            )
        return SampleBatch(
            ids=list(ids),
            x_past=x_past,
            x_full=x_full,
            x_target=x_target,
            weights=np.asarray(weights, dtype=np.float32),
            log_ids=[int(rows[i].log_id) for i in ids],
            trajectories=trajectories,
            metas=metas,
            has_x_star=has_star,
        )

    def _record_sampling(self, ids: Sequence[int]) -> None:
        """Bump times_sampled and the counters. PostgreSQL may pick this as a deadlock victim against a writer
        touching the same rows; the whole transaction is then rolled back, so retrying counts exactly once."""
        by_count: dict[int, list[int]] = {}
        for sample_id, count in Counter(ids).items():
            by_count.setdefault(count, []).append(sample_id)
        for attempt in range(10):
            try:
                with self.engine.connect() as conn, self._write_txn(conn):
                    if conn.dialect.name == "postgresql":
                        # Counters only: not waiting for the WAL flush halves a batch's cost; a crash can lose
                        # the last few milliseconds of counts, never consistency.
                        conn.exec_driver_sql("SET LOCAL synchronous_commit = off")
                    for count, group in by_count.items():
                        for chunk in _chunks(sorted(group)):
                            conn.execute(
                                update(_S).where(_S.c.id.in_(chunk)).values(times_sampled=_S.c.times_sampled + count)
                            )
                    st.bump(conn, {"sampled": len(ids), "sample_calls": 1})
                return
            except DBAPIError as exc:
                if attempt == 9 or self.engine.dialect.name == "sqlite":
                    raise
                log.debug("sampling bookkeeping retried after %s", type(exc.orig).__name__)
                time.sleep(0.01 * (attempt + 1))

    def ids(self, split: str | None = None, log_id: int | None = None) -> list[int]:
        stmt = select(_S.c.id).order_by(_S.c.id)
        if split is not None:
            stmt = stmt.where(_S.c.split == split)
        if log_id is not None:
            stmt = stmt.where(_S.c.log_id == log_id)
        with self.engine.connect() as conn:
            return [int(i) for i in conn.execute(stmt).scalars()]

    def __len__(self) -> int:
        with self.engine.connect() as conn:
            state = st.load(conn)
        return self._held(state)

    # ---- priorities and pseudo ground truth ---------------------------------------------------------------
    def update_priorities(self, ids: Sequence[int], losses: Sequence[float] | NDArray[np.floating]) -> int:
        """Priority = (|loss| + eps)^alpha for each id still in the buffer; returns how many were updated."""
        wanted = [int(i) for i in ids]
        values = check_losses(losses, len(wanted))
        latest = dict(zip(wanted, values.tolist(), strict=True))  # a repeated id: its last loss counts
        if not latest:
            return 0
        with self._writer() as conn, self._write_txn(conn):
            state = st.load(conn)
            found: list[Any] = []
            for chunk in _chunks(sorted(latest)):
                found.extend(
                    conn.execute(select(_S.c.id, _S.c.split, _S.c.slot, _S.c.priority).where(_S.c.id.in_(chunk)))
                )
            deltas: dict[str, dict[int, float]] = {s: {} for s in SPLITS}
            params = []
            for row in found:
                loss = latest[int(row.id)]
                priority = (abs(loss) + self.priority_eps) ** self.priority_alpha
                deltas[row.split][int(row.slot)] = priority - float(row.priority)
                params.append({"b_id": int(row.id), "b_priority": priority, "b_loss": loss})
            if params:
                conn.execute(
                    update(_S)
                    .where(_S.c.id == bindparam("b_id"))
                    .values(priority=bindparam("b_priority"), last_loss=bindparam("b_loss")),
                    params,
                )
            for split, split_deltas in deltas.items():
                sumtree.add(conn, split, state[st.size_key(split)], split_deltas)
            st.bump(conn, {"priority_updates": len(params)})
        return len(params)

    def set_pseudo_gt(self, sample_id: int, x_star: NDArray[np.floating], version: str) -> None:
        """Attach pseudo ground truth (stage 1's completion) to a sample; it becomes the sample's target."""
        if not isinstance(version, str) or not 0 < len(version) <= 64:
            raise InvalidFieldError("the pseudo-GT version must be a string of 1..64 characters")
        with self._writer() as conn:
            row = conn.execute(
                select(_S.c.grid_size, _S.c.x_star_key, _S.c.x_star_bytes).where(_S.c.id == sample_id)
            ).one_or_none()
            if row is None:
                raise UnknownSampleError(f"no sample with id {sample_id}")
            state_arr = check_state("x_star", x_star, int(row.grid_size))
            data = codec.encode_x_star(state_arr)
            stored = self.blobs.put(data)
            conn.rollback()
            with self._write_txn(conn):
                conn.execute(
                    update(_S)
                    .where(_S.c.id == sample_id)
                    .values(x_star_key=stored.key, x_star_bytes=len(data), pseudo_gt_version=version)
                )
                state = st.load(conn)
                state[st.BYTES] += len(data) - int(row.x_star_bytes)
                st.write(conn, state, (st.BYTES,))
            if row.x_star_key is not None and row.x_star_key != stored.key:
                self._delete_unreferenced(conn, [row.x_star_key])

    def stale_ids(self, version: str) -> list[int]:
        """Ids whose pseudo ground truth is missing or from another model version."""
        stmt = (
            select(_S.c.id)
            .where(or_(_S.c.pseudo_gt_version.is_(None), _S.c.pseudo_gt_version != version))
            .order_by(_S.c.id)
        )
        with self.engine.connect() as conn:
            return [int(i) for i in conn.execute(stmt).scalars()]

    def relabel_stale_logs(self, version: str) -> list[int]:
        """Logs holding samples that a road labeller other than ``version`` labelled, or the geometric fallback:
        what a newly promoted labeller re-labels. Samples with the log's own labels are never stale."""
        stmt = (
            select(_S.c.log_id)
            .where(
                _S.c.labels_source.in_(("learned", "geometric")),
                or_(_S.c.labeller_version.is_(None), _S.c.labeller_version != version),
            )
            .distinct()
            .order_by(_S.c.log_id)
        )
        with self.engine.connect() as conn:
            return [int(i) for i in conn.execute(stmt).scalars()]

    def relabel(self, log_id: int, samples: Sequence[BevSample]) -> int:
        """Replace the states of a log's samples in place with ``samples`` (matched by frame index) labelled
        again: new blobs, label source and labeller version; pseudo ground truth is cleared (it was made from the
        old road, regeneration refills it). Ids, splits, priorities and counters stay. Returns how many rows
        changed; samples whose frame the buffer does not hold are ignored (relabelling never adds samples)."""
        batch = list(samples)
        if not batch:
            return 0
        with self._writer() as conn:
            state = st.load(conn)
            check_batch(batch, state[st.GRID_SIZE] or None)
            rows = {
                int(r.frame_index): r
                for r in conn.execute(
                    select(
                        _S.c.id, _S.c.frame_index, _S.c.blob_key, _S.c.blob_bytes, _S.c.x_star_key, _S.c.x_star_bytes
                    ).where(_S.c.log_id == log_id)
                )
            }
            pending = [
                p for p in _parallel(lambda s: _Pending(s, log_id), batch) if int(p.sample.meta.frame_index) in rows
            ]
            self.blobs.put_many([p.blob for p in pending])
            conn.rollback()
            freed: list[str] = []
            with self._write_txn(conn):
                state = st.load(conn)
                for p in pending:
                    row = rows[int(p.sample.meta.frame_index)]
                    past, full = p.sample.observed_fraction("past"), p.sample.observed_fraction("full")
                    conn.execute(
                        update(_S)
                        .where(_S.c.id == row.id)
                        .values(
                            content_hash=p.content_hash,
                            blob_key=p.key,
                            blob_bytes=len(p.blob),
                            observed_past=past,
                            observed_full=full,
                            observed_past_bin=statistics.observed_bin(past),
                            observed_full_bin=statistics.observed_bin(full),
                            labels_source=str(p.sample.meta.labels_source)[:16],
                            labeller_version=p.sample.meta.labeller_version,
                            x_star_key=None,
                            x_star_bytes=0,
                            pseudo_gt_version=None,
                        )
                    )
                    state[st.BYTES] += len(p.blob) - int(row.blob_bytes) - int(row.x_star_bytes)
                    freed += [k for k in (row.blob_key, row.x_star_key) if k is not None and k != p.key]
                st.write(conn, state, (st.BYTES,))
            self._delete_unreferenced(conn, freed)
        log.info("log %d: %d samples re-labelled", log_id, len(pending))
        return len(pending)

    # ---- statistics and maintenance ------------------------------------------------------------------------
    def stats(self) -> BufferStats:
        with self._snapshot() as conn:
            return statistics.compute(conn, self.capacity_samples, self.capacity_bytes, self.eviction)

    def check(self) -> CheckReport:
        """Every row's blobs exist, hash right and decode; counters and slots add up (writer lock held)."""
        with self._writer():
            return maintenance.check(self.engine, self.blobs)

    def vacuum(self) -> VacuumReport:
        """Remove orphan blobs and stale temporary files, rebuild the priority trees exactly, VACUUM."""
        started = time.perf_counter()
        with self._writer() as conn:
            with self._write_txn(conn):
                known = maintenance.referenced_keys(conn)
                # Writer lock held: no writer is between its blob write and its commit, so a temporary file
                # is always a dead writer's leftover.
                sweep = self.blobs.sweep_orphans(known, tmp_grace_s=0.0)
                trees = maintenance.rebuild_trees(conn)
            database = maintenance.vacuum_database(self.engine)
        return maintenance.vacuum_report(sweep, trees, database, started)
