"""The persisted priority tree against a brute-force cumulative sum, after inserts, evictions and updates."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from sqlalchemy import select

from replay import sumtree
from replay.buffer import BufferConfig, ReplayBuffer
from replay.schema import SampleRow
from tests.replay.helpers import fake_sha, make_sample


def test_tree_matches_brute_force_after_random_operations(db_url: str, data_dir: Path) -> None:
    rng = np.random.default_rng(11)
    with ReplayBuffer(
        db_url, data_dir / "blobs", BufferConfig(capacity_samples=13, eviction="reservoir", val_fraction=0.0)
    ) as buf:
        logs = [buf.register_log(fake_sha(f"l{k}"), f"l{k}", 1).id for k in range(3)]
        k = 0
        for _ in range(12):
            count = int(rng.integers(1, 5))
            buf.add(logs[int(rng.integers(0, 3))], [make_sample(k + i) for i in range(count)])
            k += count
            held = buf.ids()
            picked = list(rng.choice(held, size=min(4, len(held)), replace=False))
            buf.update_priorities(picked, rng.exponential(2.0, size=len(picked)))
        assert buf.check().ok
        with buf.engine.connect() as conn:
            rows = conn.execute(
                select(SampleRow.slot, SampleRow.priority).where(SampleRow.split == "train").order_by(SampleRow.slot)
            ).all()
            slots = np.array([r.slot for r in rows])
            priorities = np.array([r.priority for r in rows])
            assert list(slots) == list(range(len(rows)))  # dense after evictions
            n = len(rows)
            cumulative = np.cumsum(priorities)
            assert np.isclose(sumtree.total(conn, "train", n), cumulative[-1], rtol=1e-12)
            targets = rng.random(200) * cumulative[-1]
            found = sumtree.find(conn, "train", n, targets)
            expected = np.searchsorted(cumulative, targets, side="right")
            np.testing.assert_array_equal(found, expected)
