"""Corrupt sample blobs (issue 31): the first read of a blob whose bytes fail their sha256 quarantines the samples
naming it (kept with their row and blob, counted by the statistics and the check), and every draw and training read
goes around them from then on instead of failing the job that meets them again and again."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy import select

from replay.buffer import ReplayBuffer
from replay.errors import QuarantinedSampleError
from replay.sampling import STRATEGIES
from replay.schema import SampleRow
from service.continual import ReplayMixSource, score_buffer_states
from tests.replay.helpers import fake_sha, make_sample

SIZE = 64


class _Echo:
    """Samples its input back: scoring needs a sampler, not a trained model, to read every state."""

    def sample(self, state: np.ndarray, n: int, temperature: float = 1.0, seed: int | None = None) -> np.ndarray:
        road = np.clip(state[[0]], 0.0, 1.0)
        return np.repeat(np.concatenate([road, road])[None], n, axis=0)


def _filled(buffer: ReplayBuffer, n: int = 6) -> tuple[list[int], int, str]:
    """``n`` training samples, the blob of one of them corrupted on disk: (ids, that sample's id, its blob key)."""
    log = buffer.register_log(fake_sha("drive"), "drive.mcap", 1, split="train")
    ids = buffer.add(log.id, [make_sample(seed, size=SIZE) for seed in range(n)])
    bad = ids[2]
    key = _blob_key(buffer, bad)
    path = buffer.blobs.path(key)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    return ids, bad, key


def _blob_key(buffer: ReplayBuffer, sample_id: int) -> str:
    with buffer.engine.connect() as conn:
        return str(conn.execute(select(SampleRow.blob_key).where(SampleRow.id == sample_id)).scalar_one())


def test_a_draw_that_meets_a_corrupt_blob_quarantines_its_sample_and_draws_around_it(buffer: ReplayBuffer) -> None:
    ids, bad, key = _filled(buffer)
    rng = np.random.default_rng(0)
    batch = buffer.sample(64, strategy="uniform", rng=rng)  # 6 samples, 64 draws: the corrupt one is met
    assert len(batch.ids) == 64 and bad not in batch.ids

    stats = buffer.stats()
    assert stats.quarantined == 1 and stats.samples == len(ids)  # kept, not evicted
    for strategy in STRATEGIES:
        drawn = buffer.sample(64, strategy=strategy, rng=rng)
        assert bad not in drawn.ids and len(drawn.ids) == 64, strategy
    with pytest.raises(QuarantinedSampleError, match="quarantined"):
        buffer.get([bad])
    assert buffer.get(ids, skip_quarantined=True).ids == [i for i in ids if i != bad]

    report = buffer.check()  # consistent: slots, counters and trees add up; the sample is named, not a problem
    assert report.ok and report.problems == []
    assert report.quarantined == [f"sample {bad}: quarantined: blob {key[:12]} is corrupt (sha256 mismatch)"]
    assert buffer.blobs.problem(key) == "sha256 mismatch"  # its blob is kept as it was found, for inspection
    buffer.vacuum()
    assert buffer.blobs.exists(key)


def test_training_and_scoring_read_around_a_corrupt_blob(buffer: ReplayBuffer) -> None:
    ids, bad, _ = _filled(buffer)
    # A round's new samples are read by id: the corrupt one is left out, the batch filled from the others.
    source = ReplayMixSource(buffer, ids, new_fraction=1.0, seed=0)
    for _ in range(3):
        batch = source.next_batch(8)
        assert len(batch.ids) == 8 and bad not in batch.ids
    scored = score_buffer_states(_Echo(), buffer, ids, 2, (1, 2))
    assert scored.table.ns == (1, 2)
    assert buffer.stats().quarantined == 1 and buffer.check().ok
