"""Sampling strategies: which sample ids a batch draws, and their importance weights.

Every strategy costs O(batch · log n) index lookups, never a scan, so sampling does not slow as the buffer grows:

- ``uniform``: uniform slots of the split (slots are dense, see ``replay.slots``);
- ``recency``: insertion sequence numbers drawn from an exponential age distribution (half-life a fraction of
  the split's sequence span), each resolved to the newest row at or before it;
- ``prioritized``: stratified draws over the split's priority tree (``replay.sumtree``), with importance weights
  ``(n P(i))^-beta`` normalised by the largest possible weight (the one of the smallest priority);
- ``balanced``: a uniform log of the split, then a uniform sample of that log.

All run inside one read snapshot of the caller.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import Connection, Table, func, select, tuple_

from replay import sumtree
from replay.errors import EmptyBufferError, UnknownStrategyError
from replay.schema import LogRow, SampleRow

_S = cast(Table, SampleRow.__table__)
_L = cast(Table, LogRow.__table__)


@dataclass(frozen=True)
class SamplerConfig:
    priority_beta: float = 0.4
    recency_half_life: float = 0.25  # as a fraction of the split's insertion-sequence span


@dataclass(frozen=True)
class Draw:
    ids: list[int]
    weights: NDArray[np.float32]


def _ids_by_slot(conn: Connection, split: str, slots: NDArray[np.int64]) -> list[int]:
    wanted = sorted({int(s) for s in slots})
    rows = conn.execute(select(_S.c.slot, _S.c.id).where(_S.c.split == split, _S.c.slot.in_(wanted)))
    by_slot = {int(slot): int(i) for slot, i in rows}
    return [by_slot[int(s)] for s in slots]


def _uniform(conn: Connection, split: str, n: int, size: int, rng: np.random.Generator, cfg: SamplerConfig) -> Draw:
    slots = rng.integers(0, n, size=size)
    return Draw(_ids_by_slot(conn, split, slots), np.ones(size, dtype=np.float32))


def _recency(conn: Connection, split: str, n: int, size: int, rng: np.random.Generator, cfg: SamplerConfig) -> Draw:
    low, high = conn.execute(select(func.min(_S.c.seq), func.max(_S.c.seq)).where(_S.c.split == split)).one()
    span = int(high) - int(low) + 1
    half_life = max(1.0, cfg.recency_half_life * span)
    ages = np.floor(rng.exponential(half_life / np.log(2.0), size=size)).astype(np.int64) % span
    ids = []
    for age in ages:
        target = int(high) - int(age)
        stmt = select(_S.c.id).where(_S.c.split == split, _S.c.seq <= target).order_by(_S.c.seq.desc()).limit(1)
        ids.append(int(conn.execute(stmt).scalar_one()))
    return Draw(ids, np.ones(size, dtype=np.float32))


def _prioritized(conn: Connection, split: str, n: int, size: int, rng: np.random.Generator, cfg: SamplerConfig) -> Draw:
    total = sumtree.total(conn, split, n)
    if not total > 0.0:
        return _uniform(conn, split, n, size, rng, cfg)
    # Stratified: one draw per equal slice of the mass keeps a batch from clumping on one heavy sample.
    targets = (np.arange(size) + rng.random(size)) * (total / size)
    slots = sumtree.find(conn, split, n, targets)
    rng.shuffle(slots)
    wanted = sorted({int(s) for s in slots})
    rows = conn.execute(select(_S.c.slot, _S.c.id, _S.c.priority).where(_S.c.split == split, _S.c.slot.in_(wanted)))
    by_slot = {int(slot): (int(i), float(p)) for slot, i, p in rows}
    ids = [by_slot[int(s)][0] for s in slots]
    probs = np.array([by_slot[int(s)][1] for s in slots], dtype=np.float64) / total
    p_min = conn.execute(select(func.min(_S.c.priority)).where(_S.c.split == split)).scalar_one()
    weights = (n * probs) ** -cfg.priority_beta
    w_max = (n * max(float(p_min), 1e-12) / total) ** -cfg.priority_beta
    return Draw(ids, np.minimum(weights / w_max, 1.0).astype(np.float32))


def _balanced(conn: Connection, split: str, n: int, size: int, rng: np.random.Generator, cfg: SamplerConfig) -> Draw:
    logs = conn.execute(
        select(_L.c.id, _L.c.samples).where(_L.c.split == split, _L.c.samples > 0).order_by(_L.c.id)
    ).all()
    if not logs:
        raise EmptyBufferError(f"no log of split {split!r} holds samples")
    picks = rng.integers(0, len(logs), size=size)
    pairs = [(int(logs[p].id), int(rng.integers(0, int(logs[p].samples)))) for p in picks]
    rows = conn.execute(
        select(_S.c.log_id, _S.c.log_slot, _S.c.id).where(tuple_(_S.c.log_id, _S.c.log_slot).in_(sorted(set(pairs))))
    )
    by_pair = {(int(a), int(b)): int(i) for a, b, i in rows}
    return Draw([by_pair[p] for p in pairs], np.ones(size, dtype=np.float32))


Strategy = Callable[[Connection, str, int, int, np.random.Generator, SamplerConfig], Draw]
STRATEGIES: dict[str, Strategy] = {
    "uniform": _uniform,
    "recency": _recency,
    "prioritized": _prioritized,
    "balanced": _balanced,
}


def strategy(name: str) -> Strategy:
    try:
        return STRATEGIES[name]
    except KeyError:
        raise UnknownStrategyError(f"unknown sampling strategy {name!r}; known: {', '.join(STRATEGIES)}") from None
