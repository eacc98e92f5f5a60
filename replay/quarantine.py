"""What happens to a blob found corrupt (its bytes fail their sha256), and the operator's way back.

A sample's own blob (``blob_key``: x_past, x_full, trajectory) is the only copy of the data, so the samples naming
it are quarantined: kept with their row, slots and blob for inspection, never drawn (``replay.reader``).

A pseudo ground truth (``x_star_key``) is derived data in a blob of its own: stage 1 makes it again from the
sample's x_full. So a corrupt one never quarantines its sample (that would lose sound training data); it is
dropped instead: the rows naming it lose their x_star and pseudo-GT version, so ``stale_ids`` lists them and the
next regeneration rebuilds them, and the sample's target is its x_full meanwhile. The corrupt blob is deleted, not
kept: blobs are written create-only, so while it stayed, a regeneration making the same bytes would find the name
taken and leave the corrupt copy under it.

``release`` is the way back once an operator has repaired the bytes (restored the blob from a backup, or the
object store healed): each quarantined sample whose blob verifies now is released, the others stay named with
their reason.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, cast

from sqlalchemy import Connection, Table, func, select, update

from replay import state as st
from replay.records import ReleaseReport
from replay.schema import SampleRow
from replay.store import Store, chunks

log = logging.getLogger(__name__)

_S = cast(Table, SampleRow.__table__)
_VERIFY_CHUNK = 64  # blobs verified between two progress reports

# (done, total): what ``release`` reports while it verifies blobs (``cli.output.progress_to`` takes it).
ProgressFn = Callable[[int, int | None], None]


@dataclass(frozen=True)
class CorruptOutcome:
    """What finding one corrupt blob did: samples quarantined (it was their own blob) and pseudo ground truths
    dropped (it was their x_star)."""

    quarantined: int
    x_star_dropped: int


class Quarantine:
    def __init__(self, store: Store) -> None:
        self._store = store

    def corrupt(self, key: str, reason: str) -> CorruptOutcome:
        """A read found blob ``key`` corrupt: quarantine the samples whose own blob it is, drop it where it is a
        pseudo ground truth (see the module docstring)."""
        quarantined = self.quarantine(key, reason)
        with self._store.engine.connect() as conn:
            named = conn.execute(select(func.count()).where(_S.c.x_star_key == key)).scalar_one()
        return CorruptOutcome(quarantined, self.drop_x_star(key) if named else 0)

    def quarantine(self, key: str, reason: str) -> int:
        """Mark every sample whose own blob is ``key`` quarantined with ``reason``; how many were marked now."""
        with self._store.engine.connect() as conn, self._store.write_txn(conn):
            marked = conn.execute(
                update(_S).where(_S.c.blob_key == key, _S.c.quarantined.is_(None)).values(quarantined=reason[:200])
            ).rowcount
        if marked:
            log.error("quarantined %d samples naming blob %s: %s", marked, key[:12], reason)
        return int(marked)

    def drop_x_star(self, key: str) -> int:
        """Drop the pseudo ground truth ``key`` from every sample naming it and delete its blob, when the blob is
        still corrupt; how many samples lost theirs (0: it verifies now, or no sample names it any more)."""
        store = self._store
        # Writer lock: a regeneration writing the same bytes either commits before this (and loses them here,
        # stale again) or puts its blob after the delete (and writes it afresh).
        with store.writer() as conn:
            if store.blobs.problem(key) is None:
                return 0
            with store.write_txn(conn):
                rows = conn.execute(select(_S.c.id, _S.c.x_star_bytes).where(_S.c.x_star_key == key)).all()
                _clear_x_star(conn, [(int(r.id), int(r.x_star_bytes)) for r in rows])
            store.delete_unreferenced(conn, [key])
        if rows:
            log.warning(
                "dropped the corrupt pseudo ground truth %s of %d samples (%s); the next regeneration rebuilds it",
                key[:12],
                len(rows),
                ", ".join(str(r.id) for r in rows[:10]),
            )
        return len(rows)

    def release(self, on_progress: ProgressFn | None = None) -> ReleaseReport:
        """Re-read every quarantined sample's blobs and release those whose own blob verifies (sha256 and decode),
        in one transaction under the writer lock; a released sample whose pseudo ground truth does not verify
        loses it (stale, rebuilt by the next regeneration). The rest stay quarantined, named with the reason."""
        started = time.perf_counter()
        store = self._store
        with store.writer() as conn:
            rows = conn.execute(
                select(_S.c.id, _S.c.blob_key, _S.c.x_star_key, _S.c.x_star_bytes)
                .where(_S.c.quarantined.is_not(None))
                .order_by(_S.c.id)
            ).all()
            conn.rollback()
            keys = list(dict.fromkeys(k for r in rows for k in (r.blob_key, r.x_star_key) if k is not None))
            problems = _verify(store, keys, on_progress)
            released = [r for r in rows if problems[r.blob_key] is None]
            stale = [r for r in released if r.x_star_key is not None and problems[r.x_star_key] is not None]
            with store.write_txn(conn):
                for chunk in chunks([int(r.id) for r in released]):
                    conn.execute(update(_S).where(_S.c.id.in_(chunk)).values(quarantined=None))
                _clear_x_star(conn, [(int(r.id), int(r.x_star_bytes)) for r in stale])
                st.bump(conn, {st.RELEASED: len(released)})
            # The quarantined samples kept their blobs as found; only a released one's bad pseudo GT goes.
            store.delete_unreferenced(conn, [str(r.x_star_key) for r in stale])
        remaining = [
            f"sample {r.id}: blob {r.blob_key[:12]} {problems[r.blob_key]}" for r in rows if problems[r.blob_key]
        ]
        if released:
            log.info("released %d quarantined samples whose blobs verify again", len(released))
        return ReleaseReport(
            ok=not remaining,
            quarantined=len(rows),
            blobs_checked=len(keys),
            released=[int(r.id) for r in released],
            x_star_dropped=[int(r.id) for r in stale],
            remaining=remaining,
            seconds=time.perf_counter() - started,
        )


def _verify(store: Store, keys: Sequence[str], on_progress: ProgressFn | None) -> dict[str, str | None]:
    """Each key's problem (None: it verifies), read in chunks so a long run reports progress."""
    problems: dict[str, str | None] = {}
    for start in range(0, len(keys), _VERIFY_CHUNK):
        chunk = list(keys[start : start + _VERIFY_CHUNK])
        problems.update(zip(chunk, store.blobs.problems(chunk), strict=True))
        if on_progress is not None:
            on_progress(len(problems), len(keys))
    return problems


def _clear_x_star(conn: Connection, rows: Sequence[tuple[int, int]]) -> None:
    """Rows ``(id, x_star_bytes)`` lose their pseudo ground truth (stale from now on): inside a write transaction
    under the writer lock, which the byte counter needs."""
    if not rows:
        return
    for chunk in chunks([sample_id for sample_id, _ in rows]):
        conn.execute(
            update(_S).where(_S.c.id.in_(chunk)).values(x_star_key=None, x_star_bytes=0, pseudo_gt_version=None)
        )
    state: dict[str, Any] = st.load(conn)
    state[st.BYTES] -= sum(nbytes for _, nbytes in rows)
    st.write(conn, state, (st.BYTES,))
    st.bump(conn, {st.X_STAR_CORRUPT: len(rows)})
