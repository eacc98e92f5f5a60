"""A corrupt pseudo ground truth (issue 31): x_star is derived data in a blob of its own, so a read that finds it
failing its sha256 does not quarantine the sample (its own blob is sound training data); the x_star is dropped
and its blob deleted, the sample reads on with x_full as its target, and the next stale regeneration rebuilds it,
writing the same bytes under the same key afresh. SQLite and PostgreSQL."""

from __future__ import annotations

import numpy as np
import pytest

from replay.buffer import ReplayBuffer
from service.pseudo_gt import regenerate_buffer
from tests.replay.helpers import corrupt_blob, fake_sha, make_sample, stored_key
from tests.worldmodel.pseudo_gt.test_regeneration import SMALL
from tests.worldmodel.pseudo_gt.toy_worlds import ToySource, toy_pairs
from worldmodel.pseudo_gt import PseudoGroundTruth, train_stage1

SIZE = 64


@pytest.fixture(scope="module")
def stage1(tmp_path_factory: pytest.TempPathFactory) -> PseudoGroundTruth:
    """A small real stage-1 model (two steps on toy worlds): regeneration writes what it fills."""
    x_past, x_full, _ = toy_pairs(8, SIZE, seed=1)
    folder = train_stage1(ToySource(x_past, x_full), SMALL, tmp_path_factory.mktemp("stage1"), score_states=4).path
    return PseudoGroundTruth.load(folder)


def _filled(buffer: ReplayBuffer, n: int = 6) -> list[int]:
    log = buffer.register_log(fake_sha("drive"), "drive.mcap", 1, split="train")
    return buffer.add(log.id, [make_sample(seed, size=SIZE) for seed in range(n)])


def test_a_get_that_meets_a_corrupt_x_star_drops_it_and_reads_the_sample(buffer: ReplayBuffer) -> None:
    ids = _filled(buffer)
    sample_id = ids[1]
    x_star = make_sample(9, size=SIZE).x_full
    buffer.set_pseudo_gt(sample_id, x_star, "s1")
    key = stored_key(buffer, sample_id, "x_star_key")
    assert key is not None
    corrupt_blob(buffer, key)

    batch = buffer.get(ids)  # no QuarantinedSampleError: the sample itself is sound
    assert batch.ids == ids and not batch.has_x_star.any()
    np.testing.assert_array_equal(batch.x_target[1], batch.x_full[1])
    stats = buffer.stats()
    assert stats.quarantined == 0 and stats.counters["x_star_corrupt"] == 1
    assert stats.pseudo_gt.with_x_star == 0 and stats.x_star_bytes == 0
    assert sample_id in buffer.stale_ids("s1") and stored_key(buffer, sample_id, "x_star_key") is None
    assert not buffer.blobs.exists(key)  # deleted, so the same bytes can be written under the key again
    assert buffer.check().ok  # the byte counter dropped the x_star's bytes

    buffer.set_pseudo_gt(sample_id, x_star, "s1")  # the same stage-1 version writes the same bytes
    assert stored_key(buffer, sample_id, "x_star_key") == key and buffer.blobs.problem(key) is None
    again = buffer.get([sample_id])
    assert again.has_x_star[0] and np.allclose(again.x_target[0], x_star, atol=0.01)  # stored quantised


def test_a_draw_that_meets_a_corrupt_x_star_keeps_drawing_its_sample(buffer: ReplayBuffer) -> None:
    ids = _filled(buffer)
    buffer.set_pseudo_gt(ids[3], make_sample(9, size=SIZE).x_full, "s1")
    key = stored_key(buffer, ids[3], "x_star_key")
    assert key is not None
    corrupt_blob(buffer, key)

    batch = buffer.sample(64, rng=np.random.default_rng(0))  # 6 samples, 64 draws: it is met
    assert ids[3] in batch.ids and not batch.has_x_star.any()
    stats = buffer.stats()
    assert stats.quarantined == 0 and stats.counters["x_star_corrupt"] == 1 and buffer.check().ok


def test_the_next_stale_regeneration_rebuilds_a_dropped_x_star(buffer: ReplayBuffer, stage1: PseudoGroundTruth) -> None:
    ids = _filled(buffer, 4)
    first = regenerate_buffer(buffer, stage1, "stale")
    assert first.processed == len(ids) and buffer.stale_ids(stage1.version) == []
    sample_id = ids[2]
    key = stored_key(buffer, sample_id, "x_star_key")
    assert key is not None
    written = buffer.get([sample_id]).x_target[0].copy()
    corrupt_blob(buffer, key)
    buffer.get(ids)  # training's read meets it
    assert buffer.stale_ids(stage1.version) == [sample_id]

    second = regenerate_buffer(buffer, stage1, "stale")
    assert (second.candidates, second.processed, second.skipped) == (1, 1, [])
    # The same version fills the same x_star: the same key, written afresh instead of left corrupt under it.
    assert stored_key(buffer, sample_id, "x_star_key") == key and buffer.blobs.problem(key) is None
    rebuilt = buffer.get([sample_id])
    assert rebuilt.has_x_star[0] and np.array_equal(rebuilt.x_target[0], written)
    assert buffer.stale_ids(stage1.version) == [] and buffer.check().ok
