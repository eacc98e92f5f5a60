"""Prioritized replay's write side: a loss per sample becomes its priority ``(|loss| + eps)^alpha``, in the rows
and in the split's priority tree (``replay.sumtree``) the prioritized sampler draws from."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import Table, bindparam, select, update

from replay import state as st
from replay import sumtree
from replay.records import SPLITS
from replay.schema import SampleRow
from replay.store import Store, chunks
from replay.validation import check_losses

_S = cast(Table, SampleRow.__table__)


class PriorityUpdater:
    def __init__(self, store: Store, alpha: float, eps: float) -> None:
        self._store = store
        self._alpha = alpha
        self._eps = eps

    def update(self, ids: Sequence[int], losses: Sequence[float] | NDArray[np.floating]) -> int:
        """Set the priority of each id still in the buffer; returns how many were updated."""
        wanted = [int(i) for i in ids]
        values = check_losses(losses, len(wanted))
        latest = dict(zip(wanted, values.tolist(), strict=True))  # a repeated id: its last loss counts
        if not latest:
            return 0
        store = self._store
        with store.writer() as conn, store.write_txn(conn):
            state = st.load(conn)
            found: list[Any] = []
            # Rows are locked in ascending id order, as the sampler's bookkeeping locks them (replay.reader): two
            # transactions that lock in one order cannot deadlock on PostgreSQL (a writer lost such a race once).
            for chunk in chunks(sorted(latest)):
                rows = select(_S.c.id, _S.c.split, _S.c.slot, _S.c.priority).where(_S.c.id.in_(chunk))
                found.extend(conn.execute(rows.order_by(_S.c.id).with_for_update()))
            deltas: dict[str, dict[int, float]] = {s: {} for s in SPLITS}
            params = []
            for row in found:
                loss = latest[int(row.id)]
                priority = (abs(loss) + self._eps) ** self._alpha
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
