"""A Fenwick (binary indexed) tree over one split's sample priorities, persisted in ``priority_tree``.

Position ``p`` (1-based) is the sample at ``slot = p - 1``; node ``i`` stores the sum of positions
``i - lowbit(i) + 1 .. i``. Everything a prioritized sampler needs stays O(log n) rows per operation:

- ``append``: new node ``j`` = its value + the sums of its children ``j - 1, j - 2, j - 4, …`` (< lowbit(j));
- ``add``: a changed priority walks ``i, i + lowbit(i), …`` up to n;
- ``truncate``: dropping the last positions deletes their nodes (no node below covers them);
- ``find``: the classic top-down descent, batched: one query per level for all draws of a batch, and one
  query for the few top levels together.

Floating-point deltas drift by ~1e-16 relative per update; ``rebuild`` (run by vacuum) recomputes exactly.
All calls must run inside the caller's transaction; writers hold the buffer's writer lock.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from typing import cast

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import Connection, Table, bindparam, delete, insert, select, update

from replay.schema import PriorityNodeRow

_T = cast(Table, PriorityNodeRow.__table__)
# Levels whose candidate nodes are this few are fetched in one query instead of one query per level.
_TOP_NODES = 512


def lowbit(i: int) -> int:
    return i & -i


def _fetch(conn: Connection, split: str, nodes: Iterable[int]) -> dict[int, float]:
    wanted = sorted(set(nodes))
    found: dict[int, float] = {}
    for start in range(0, len(wanted), 900):  # stay below SQLite's bound-parameter limits
        chunk = wanted[start : start + 900]
        rows = conn.execute(select(_T.c.node, _T.c.total).where(_T.c.split == split, _T.c.node.in_(chunk)))
        found.update({int(node): float(total) for node, total in rows})
    return found


def append(conn: Connection, split: str, n: int, values: Sequence[float]) -> None:
    """Add positions ``n + 1 .. n + len(values)`` (the tree held ``n`` positions)."""
    if not values:
        return
    end = n + len(values)
    children: dict[int, list[int]] = {}
    existing: set[int] = set()
    for j in range(n + 1, end + 1):
        kids = []
        step = 1
        while step < lowbit(j):
            kids.append(j - step)
            step <<= 1
        children[j] = kids
        existing.update(k for k in kids if k <= n)
    known = _fetch(conn, split, existing)
    rows = []
    for offset, j in enumerate(range(n + 1, end + 1)):
        total = float(values[offset]) + sum(known.get(k, 0.0) for k in children[j])
        known[j] = total
        rows.append({"split": split, "node": j, "total": total})
    conn.execute(insert(_T), rows)


def add(conn: Connection, split: str, n: int, deltas: Mapping[int, float]) -> None:
    """Add ``deltas[slot]`` to the priorities at those slots (positions ``slot + 1``) of a tree of ``n``."""
    acc: dict[int, float] = defaultdict(float)
    for slot, delta in deltas.items():
        if delta == 0.0:
            continue
        i = slot + 1
        while i <= n:
            acc[i] += delta
            i += lowbit(i)
    if not acc:
        return
    stmt = (
        update(_T)
        .where(_T.c.split == bindparam("b_split"), _T.c.node == bindparam("b_node"))
        .values(total=_T.c.total + bindparam("b_delta"))
    )
    conn.execute(stmt, [{"b_split": split, "b_node": i, "b_delta": d} for i, d in acc.items()])


def truncate(conn: Connection, split: str, n: int) -> None:
    """Drop every position beyond ``n``."""
    conn.execute(delete(_T).where(_T.c.split == split, _T.c.node > n))


def total(conn: Connection, split: str, n: int) -> float:
    """Sum of all ``n`` priorities."""
    chain = []
    i = n
    while i > 0:
        chain.append(i)
        i -= lowbit(i)
    known = _fetch(conn, split, chain)
    return float(sum(known.get(i, 0.0) for i in chain))


def find(conn: Connection, split: str, n: int, targets: NDArray[np.float64]) -> NDArray[np.int64]:
    """For each target mass ``u`` in [0, total), the slot whose cumulative priority interval holds ``u``."""
    if n <= 0:
        raise ValueError("find on an empty tree")
    pos = np.zeros(len(targets), dtype=np.int64)
    rem = np.asarray(targets, dtype=np.float64).copy()
    step = 1 << (n.bit_length() - 1)
    # The first levels only ever visit multiples of a large power of two: few nodes, fetch them at once.
    top_step = step
    while top_step > 1 and n // (top_step // 2) <= _TOP_NODES:
        top_step //= 2
    cache = _fetch(conn, split, range(top_step, n + 1, top_step))
    while step >= 1:
        cand = pos + step
        valid = cand <= n
        if step < top_step:
            cache.update(_fetch(conn, split, (int(c) for c in np.unique(cand[valid]))))
        sums = np.array([cache.get(int(c), 0.0) if ok else np.inf for c, ok in zip(cand, valid, strict=True)])
        go = valid & (sums <= rem)
        pos[go] = cand[go]
        rem[go] -= sums[go]
        step >>= 1
    # pos is the number of positions whose prefix sum is <= u, i.e. the 0-based slot holding u; float drift
    # can push u past the last position, so clamp.
    return np.minimum(pos, n - 1)


def rebuild(conn: Connection, split: str, priorities: NDArray[np.float64]) -> None:
    """Replace the tree by one built exactly from ``priorities`` (indexed by slot)."""
    truncate(conn, split, 0)
    n = len(priorities)
    if n == 0:
        return
    tree = np.concatenate([[0.0], np.asarray(priorities, dtype=np.float64)])
    for i in range(1, n + 1):  # O(n) in-place build: push each node's sum into its parent
        parent = i + lowbit(i)
        if parent <= n:
            tree[parent] += tree[i]
    rows = [{"split": split, "node": i, "total": float(tree[i])} for i in range(1, n + 1)]
    for start in range(0, n, 5000):
        conn.execute(insert(_T), rows[start : start + 5000])
