"""Rewriting stored samples in place: pseudo ground truth attached as a sample's target, and a log's samples
re-labelled by a newer road labeller. Ids, splits, priorities and counters stay; only blobs and labels change."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import cast

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import Table, or_, select, update

from perception.sample import BevSample
from replay import codec, statistics
from replay import state as st
from replay.errors import InvalidFieldError, UnknownSampleError
from replay.parallel import parallel_map
from replay.pending import PendingSample
from replay.schema import SampleRow
from replay.store import Store
from replay.validation import check_batch, check_state

log = logging.getLogger(__name__)

_S = cast(Table, SampleRow.__table__)


class TargetWriter:
    def __init__(self, store: Store) -> None:
        self._store = store

    def set_pseudo_gt(self, sample_id: int, x_star: NDArray[np.floating], version: str) -> None:
        """Attach pseudo ground truth (stage 1's completion) to a sample; it becomes the sample's target."""
        if not isinstance(version, str) or not 0 < len(version) <= 64:
            raise InvalidFieldError("the pseudo-GT version must be a string of 1..64 characters")
        store = self._store
        with store.writer() as conn:
            row = conn.execute(
                select(_S.c.grid_size, _S.c.x_star_key, _S.c.x_star_bytes).where(_S.c.id == sample_id)
            ).one_or_none()
            if row is None:
                raise UnknownSampleError(f"no sample with id {sample_id}")
            state_arr = check_state("x_star", x_star, int(row.grid_size))
            data = codec.encode_x_star(state_arr)
            stored = store.blobs.put(data)
            conn.rollback()
            with store.write_txn(conn):
                conn.execute(
                    update(_S)
                    .where(_S.c.id == sample_id)
                    .values(x_star_key=stored.key, x_star_bytes=len(data), pseudo_gt_version=version)
                )
                state = st.load(conn)
                state[st.BYTES] += len(data) - int(row.x_star_bytes)
                st.write(conn, state, (st.BYTES,))
            if row.x_star_key is not None and row.x_star_key != stored.key:
                store.delete_unreferenced(conn, [row.x_star_key])

    def stale_ids(self, version: str) -> list[int]:
        """Ids whose pseudo ground truth is missing or from another model version."""
        stmt = (
            select(_S.c.id)
            .where(or_(_S.c.pseudo_gt_version.is_(None), _S.c.pseudo_gt_version != version))
            .order_by(_S.c.id)
        )
        with self._store.engine.connect() as conn:
            return [int(i) for i in conn.execute(stmt).scalars()]

    def relabel_stale_logs(self, version: str) -> list[int]:
        """Logs holding samples that a road labeller other than ``version`` labelled, or the geometric fallback."""
        stmt = (
            select(_S.c.log_id)
            .where(
                _S.c.labels_source.in_(("learned", "geometric")),
                or_(_S.c.labeller_version.is_(None), _S.c.labeller_version != version),
            )
            .distinct()
            .order_by(_S.c.log_id)
        )
        with self._store.engine.connect() as conn:
            return [int(i) for i in conn.execute(stmt).scalars()]

    def relabel(self, log_id: int, samples: Sequence[BevSample]) -> int:
        """Replace the states of a log's samples in place (matched by frame index); see ``ReplayBuffer.relabel``."""
        batch = list(samples)
        if not batch:
            return 0
        store = self._store
        with store.writer() as conn:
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
                p
                for p in parallel_map(lambda s: PendingSample(s, log_id), batch)
                if int(p.sample.meta.frame_index) in rows
            ]
            store.blobs.put_many([p.blob for p in pending])
            conn.rollback()
            freed: list[str] = []
            with store.write_txn(conn):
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
            store.delete_unreferenced(conn, freed)
        log.info("log %d: %d samples re-labelled", log_id, len(pending))
        return len(pending)
