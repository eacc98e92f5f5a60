"""Capacity eviction: which row makes room. ``fifo`` removes the oldest insertion; ``reservoir`` a uniform row
(Algorithm R's victim), its random choice derived from the seed and the counters so it is reproducible."""

from __future__ import annotations

from typing import cast

import numpy as np
from sqlalchemy import Connection, Table, select

from replay import slots
from replay import state as st
from replay.records import SPLITS
from replay.schema import SampleRow

_S = cast(Table, SampleRow.__table__)
EVICTIONS = ("fifo", "reservoir")


def held(state: dict[str, int]) -> int:
    """Samples held in all splits, by the counters."""
    return sum(state[st.size_key(s)] for s in SPLITS)


class Evictor:
    """Removes one row at a time under ``eviction`` (one of ``EVICTIONS``), inside the caller's write transaction."""

    def __init__(self, eviction: str, seed: int) -> None:
        self.eviction = eviction
        self.seed = seed

    def evict_one(
        self,
        conn: Connection,
        state: dict[str, int],
        log_samples: dict[int, int],
        rng: np.random.Generator | None,
        evicted_ids: set[int],
        freed: list[str],
    ) -> None:
        """Remove the victim row (slots kept dense), adding its id to ``evicted_ids`` and its blobs to ``freed``."""
        if self.eviction == "fifo":
            row = conn.execute(select(*slots.VICTIM_COLUMNS).order_by(_S.c.seq).limit(1)).one()
        else:
            rng = rng if rng is not None else np.random.default_rng([self.seed, state[st.SEQ], state["evicted"]])
            r = int(rng.integers(0, held(state)))
            n_train = state[st.size_key("train")]
            split, slot = ("train", r) if r < n_train else ("val", r - n_train)
            row = conn.execute(select(*slots.VICTIM_COLUMNS).where(_S.c.split == split, _S.c.slot == slot)).one()
        victim = slots.victim_from_row(row)
        slots.remove_row(conn, victim, state, log_samples)
        evicted_ids.add(victim.id)
        freed.append(victim.blob_key)
        if victim.x_star_key is not None:
            freed.append(victim.x_star_key)
