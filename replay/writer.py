"""Inserting samples: validate a batch, encode and store its blobs, then one transaction that inserts the rows,
applies the reservoir's decisions and evicts down to capacity. All or nothing, and idempotent: a sample already
stored (same arrays, log, frame and time) gives its existing id.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import cast

import numpy as np
from sqlalchemy import Connection, Table, func, select

from perception.sample import BevSample
from replay import slots, statistics
from replay import state as st
from replay.errors import CapacityError, UnknownLogError
from replay.eviction import Evictor, held
from replay.parallel import parallel_map
from replay.pending import PendingSample
from replay.records import SPLITS, AddReport
from replay.schema import LogRow, SampleRow, utcnow
from replay.store import Store, chunks
from replay.validation import check_batch

log = logging.getLogger(__name__)

_S = cast(Table, SampleRow.__table__)
_L = cast(Table, LogRow.__table__)
INPUT_X_STAR_VERSION = "input"  # the version of an x_star that came with the sample


class SampleWriter:
    """Adds samples under a capacity (``capacity_samples`` and/or ``capacity_bytes``) kept by ``evictor``.

    Under ``reservoir`` eviction every new sample is an offer of Algorithm R, its random choice derived from
    ``seed`` and the offer count so it is reproducible across restarts."""

    def __init__(
        self,
        store: Store,
        evictor: Evictor,
        capacity_samples: int | None,
        capacity_bytes: int | None,
    ) -> None:
        self._store = store
        self._evictor = evictor
        self._capacity_samples = capacity_samples
        self._capacity_bytes = capacity_bytes

    def add(self, log_id: int, samples: Sequence[BevSample]) -> AddReport:
        """Insert a batch, all or nothing: validated first, blobs written and fsynced, then one transaction."""
        batch = list(samples)
        if not batch:
            return AddReport([], 0, 0, 0, 0)
        store = self._store
        with store.writer() as conn:
            state = st.load(conn)
            grid = check_batch(batch, state[st.GRID_SIZE] or None)
            log_row = conn.execute(select(_L.c.split).where(_L.c.id == log_id)).one_or_none()
            if log_row is None:
                raise UnknownLogError(f"no log with id {log_id}")
            pending = parallel_map(lambda s: PendingSample(s, log_id), batch)
            if self._capacity_bytes is not None:
                biggest = max(p.nbytes for p in pending)
                if biggest > self._capacity_bytes:
                    raise CapacityError(f"a sample of {biggest} bytes cannot fit capacity_bytes={self._capacity_bytes}")
            existing = self._existing(conn, [p.content_hash for p in pending])
            conn.rollback()
            fresh = self._plan(pending, existing, state)
            to_write = [p.blob for p in fresh if p.accept]
            to_write += [p.x_star for p in fresh if p.accept and p.x_star is not None]
            store.blobs.put_many(to_write)
            with store.write_txn(conn):
                report, freed = self._apply(conn, log_id, str(log_row.split), int(grid or 0), pending, existing)
            store.delete_unreferenced(conn, freed)
        log.debug("add to log %d: %s", log_id, report)
        return report

    def _existing(self, conn: Connection, hashes: list[str]) -> dict[str, int]:
        found: dict[str, int] = {}
        for chunk in chunks(sorted(set(hashes))):
            rows = conn.execute(select(_S.c.content_hash, _S.c.id).where(_S.c.content_hash.in_(chunk)))
            found.update({str(h): int(i) for h, i in rows})
        return found

    def _plan(
        self, pending: list[PendingSample], existing: dict[str, int], state: dict[str, int]
    ) -> list[PendingSample]:
        """Decide which new samples the reservoir takes (all of them under FIFO); returns the new ones."""
        seen_hashes: set[str] = set()
        fresh = []
        count = held(state)
        offered = state[st.RESERVOIR_SEEN]
        cap = self._capacity_samples
        for p in pending:
            if p.content_hash in existing or p.content_hash in seen_hashes:
                continue
            seen_hashes.add(p.content_hash)
            fresh.append(p)
            offered += 1
            p.rng = np.random.default_rng([self._evictor.seed, offered])
            if self._evictor.eviction == "reservoir" and cap is not None and count >= cap:
                # Algorithm R: the i-th offer replaces a uniform victim with probability cap / i.
                p.accept = int(p.rng.integers(0, offered)) < cap
            count = count + 1 if cap is None else min(cap, count + 1)
        return fresh

    def _apply(
        self,
        conn: Connection,
        log_id: int,
        split: str,
        grid: int,
        pending: list[PendingSample],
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
            if self._capacity_samples is not None and held(state) >= self._capacity_samples:
                self._evictor.evict_one(conn, state, log_samples, p.rng, evicted_ids, freed)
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
        if self._capacity_bytes is not None:
            while state[st.BYTES] > self._capacity_bytes and held(state) > 0:
                self._evictor.evict_one(conn, state, log_samples, None, evicted_ids, freed)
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
