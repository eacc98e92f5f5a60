"""Reading samples: draw a batch by a strategy (``replay.sampling``) inside one snapshot, or fetch ids; decode
their blobs into stacked arrays; count the draw in ``times_sampled`` and the counters.

A blob whose bytes fail their sha256 (``CorruptBlobError``) fails every read of it, so retrying a job that meets
one only fails it again: the samples whose own blob it is are quarantined instead (``samples.quarantined`` says
why), and where it is a pseudo ground truth, that is dropped and the read goes on with x_full as the target
(``replay.quarantine``). A quarantined sample keeps its row, slots and blob for inspection, but draws skip it (its
positions are drawn again) and ``get`` refuses it (``QuarantinedSampleError``) or, with ``skip_quarantined``,
leaves it out of the batch.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import Connection, Table, select, update
from sqlalchemy.exc import DBAPIError

from perception.sample import SampleMeta
from replay import codec, sampling
from replay import state as st
from replay.blobs import CorruptBlobError
from replay.errors import BlobError, EmptyBufferError, InvalidFieldError, QuarantinedSampleError, UnknownSampleError
from replay.parallel import parallel_map
from replay.quarantine import CorruptOutcome, Quarantine
from replay.records import SPLITS, SampleBatch
from replay.schema import LogRow, SampleRow
from replay.store import Store, chunks

log = logging.getLogger(__name__)

_S = cast(Table, SampleRow.__table__)
_L = cast(Table, LogRow.__table__)
_SAMPLE_ATTEMPTS = 5
_QUARANTINE_REDRAWS = 20  # draws of the positions that fell on quarantined samples before a split counts as empty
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
    _S.c.quarantined,
    _L.c.original_name,
)


class SampleReader:
    """Draws and fetches samples; ``rng`` is the default generator of draws that bring none."""

    def __init__(
        self, store: Store, config: sampling.SamplerConfig, rng: np.random.Generator, quarantine: Quarantine
    ) -> None:
        self._store = store
        self.config = config
        self._rng = rng
        self._quarantine = quarantine

    def sample(
        self,
        batch_size: int,
        strategy: str,
        split: str,
        *,
        rng: np.random.Generator | None,
        record: bool,
        priority_beta: float | None,
    ) -> SampleBatch:
        """Draw a batch (with replacement) from a split; see ``ReplayBuffer.sample``, which holds the defaults."""
        draw_fn = sampling.strategy(strategy)
        if batch_size < 1:
            raise InvalidFieldError(f"batch_size must be at least 1, got {batch_size}")
        if split not in SPLITS:
            raise InvalidFieldError(f"split must be one of {SPLITS}, got {split!r}")
        generator = rng if rng is not None else self._rng
        config = self.config
        if priority_beta is not None:
            if not 0.0 <= priority_beta <= 1.0:
                raise InvalidFieldError(f"priority_beta must be in [0, 1], got {priority_beta}")
            config = dataclasses.replace(config, priority_beta=priority_beta)
        attempt = 0
        # Each corrupt blob met quarantines its samples or drops its pseudo ground truth, so the draws around them
        # end; the bound (a sample's blob and its x_star per position, and a few more) is a backstop.
        for _ in range(2 * batch_size + _SAMPLE_ATTEMPTS):
            draw, rows = self._draw(draw_fn, split, batch_size, generator, config)
            try:
                batch = self._assemble(draw.ids, rows, draw.weights)
            except CorruptBlobError as exc:
                self.corrupt(exc)
                continue
            except BlobError:
                # A concurrent eviction removed a drawn sample after our snapshot: draw again.
                attempt += 1
                if attempt == _SAMPLE_ATTEMPTS:
                    raise
                continue
            if record:
                self._record_sampling(draw.ids)
            return batch
        raise BlobError(f"could not draw a batch of the {split} split: too many corrupt blobs met")

    def get(self, ids: Sequence[int], *, skip_quarantined: bool = False) -> SampleBatch:
        """The samples with these ids, in this order (``UnknownSampleError`` for any not in the buffer,
        ``QuarantinedSampleError`` for a quarantined one, or one whose blob is found corrupt now). With
        ``skip_quarantined`` those are left out of the batch instead (its ``ids`` say which are in it)."""
        wanted = [int(i) for i in ids]
        if not wanted:
            raise InvalidFieldError("get needs at least one id")
        for _ in range(2 * len(wanted) + 1):  # each corrupt blob met is met once: its own and its x_star
            with self._store.snapshot() as conn:
                rows = self._rows(conn, wanted)
            missing = sorted(set(wanted) - rows.keys())
            if missing:
                raise UnknownSampleError(f"samples not in the buffer: {missing[:10]}")
            held = [i for i in wanted if rows[i].quarantined is not None]
            if held and not skip_quarantined:
                raise QuarantinedSampleError(f"samples quarantined: {held[:10]} ({rows[held[0]].quarantined})")
            sound = [i for i in wanted if rows[i].quarantined is None]
            try:
                return self._assemble(sound, rows, np.ones(len(sound), dtype=np.float32))
            except CorruptBlobError as exc:
                # A dropped pseudo ground truth only changes the target: read the same ids again.
                if self.corrupt(exc).quarantined and not skip_quarantined:
                    raise QuarantinedSampleError(f"samples naming {exc} are quarantined now") from exc
        raise BlobError(f"could not read samples {wanted[:10]}: too many corrupt blobs met")

    def corrupt(self, exc: CorruptBlobError) -> CorruptOutcome:
        """A read met a corrupt blob: its samples quarantined, or its pseudo ground truth dropped."""
        return self._quarantine.corrupt(exc.key, str(exc))

    def _draw(
        self,
        draw_fn: sampling.Strategy,
        split: str,
        batch_size: int,
        generator: np.random.Generator,
        config: sampling.SamplerConfig,
    ) -> tuple[sampling.Draw, dict[int, Any]]:
        """One draw in one snapshot, around quarantined samples, and the rows it names."""
        with self._store.snapshot() as conn:
            n = st.load(conn)[st.size_key(split)]
            if n == 0:
                raise EmptyBufferError(f"the {split} split of the buffer is empty")
            draw = draw_fn(conn, split, n, batch_size, generator, config)
            rows = self._rows(conn, draw.ids)

            def redraw(k: int) -> sampling.Draw:
                return draw_fn(conn, split, n, k, generator, config)

            return self._around_quarantined(conn, draw, rows, redraw), rows

    def _around_quarantined(
        self, conn: Connection, draw: sampling.Draw, rows: dict[int, Any], redraw: Callable[[int], sampling.Draw]
    ) -> sampling.Draw:
        """``draw`` with the positions that fell on quarantined samples drawn again (``rows`` gains the new ones);
        ``EmptyBufferError`` when the redraws keep finding only quarantined samples."""
        ids, weights = list(draw.ids), np.array(draw.weights, dtype=np.float32)
        for _ in range(_QUARANTINE_REDRAWS):
            held = [b for b, i in enumerate(ids) if rows[i].quarantined is not None]
            if not held:
                return sampling.Draw(ids, weights)
            again = redraw(len(held))
            rows.update(self._rows(conn, again.ids))
            for b, sample_id, weight in zip(held, again.ids, again.weights, strict=True):
                ids[b], weights[b] = sample_id, weight
        raise EmptyBufferError("the samples drawn again keep being quarantined ones: the split holds few others")

    def ids(self, split: str | None = None, log_id: int | None = None) -> list[int]:
        stmt = select(_S.c.id).order_by(_S.c.id)
        if split is not None:
            stmt = stmt.where(_S.c.split == split)
        if log_id is not None:
            stmt = stmt.where(_S.c.log_id == log_id)
        with self._store.engine.connect() as conn:
            return [int(i) for i in conn.execute(stmt).scalars()]

    def _rows(self, conn: Connection, ids: Sequence[int]) -> dict[int, Any]:
        rows: dict[int, Any] = {}
        unique = sorted(set(ids))
        for chunk in chunks(unique):
            stmt = select(*_ROW_COLUMNS).join(_L, _L.c.id == _S.c.log_id).where(_S.c.id.in_(chunk))
            rows.update({int(r.id): r for r in conn.execute(stmt)})
        return rows

    def _assemble(self, ids: list[int], rows: dict[int, Any], weights: NDArray[np.float32]) -> SampleBatch:
        size = int(next(iter(rows.values())).grid_size)  # ids may be empty: every sample asked for quarantined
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
        # Every blob of the batch fetched first, together: from a bucket each read is a round trip, and they overlap.
        wanted = [k for b in first.values() for k in (rows[ids[b]].blob_key, rows[ids[b]].x_star_key) if k]
        fetched = dict(zip(wanted, self._store.blobs.read_many(wanted), strict=True))

        def decode(b: int) -> NDArray[np.float32]:
            row = rows[ids[b]]
            arrays = codec.decode(fetched[row.blob_key], {"x_past": x_past[b], "x_full": x_full[b]})
            if row.x_star_key is not None:
                codec.decode(fetched[row.x_star_key], {"x_star": x_target[b]})
                has_star[b] = True
            else:
                x_target[b] = x_full[b]
            return arrays["trajectory"]

        decoded = dict(zip(first.values(), parallel_map(decode, list(first.values())), strict=True))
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
        engine = self._store.engine
        for attempt in range(10):
            try:
                with engine.connect() as conn, self._store.write_txn(conn):
                    if conn.dialect.name == "postgresql":
                        # Counters only: not waiting for the WAL flush halves a batch's cost; a crash can lose
                        # the last few milliseconds of counts, never consistency.
                        conn.exec_driver_sql("SET LOCAL synchronous_commit = off")
                    # Lock the rows in ascending id order first (the priority update does the same), then bump
                    # them per count: the updates below then wait for no row lock, so no cycle can form.
                    for chunk in chunks(sorted(set(ids))):
                        conn.execute(select(_S.c.id).where(_S.c.id.in_(chunk)).order_by(_S.c.id).with_for_update())
                    for count, group in by_count.items():
                        for chunk in chunks(sorted(group)):
                            conn.execute(
                                update(_S).where(_S.c.id.in_(chunk)).values(times_sampled=_S.c.times_sampled + count)
                            )
                    st.bump(conn, {"sampled": len(ids), "sample_calls": 1})
                return
            except DBAPIError as exc:
                if attempt == 9 or engine.dialect.name == "sqlite":
                    raise
                log.debug("sampling bookkeeping retried after %s", type(exc.orig).__name__)
                time.sleep(0.01 * (attempt + 1))
