"""Releasing quarantined samples (issue 31): once an operator has repaired a quarantined sample's blob (restored it
from a backup, or the object store healed), ``release`` verifies it again and gives the sample back to sampling;
a sample whose blob still fails stays quarantined, named with what is wrong. SQLite and PostgreSQL."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy import update

from replay import codec
from replay.buffer import ReplayBuffer
from replay.errors import QuarantinedSampleError
from replay.schema import SampleRow
from tests.replay.helpers import corrupt_blob, fake_sha, make_sample, stored_key

SIZE = 64


def _quarantined(buffer: ReplayBuffer, n: int = 6) -> tuple[list[int], int, str, bytes]:
    """``n`` training samples, one of them quarantined by a draw that met its corrupted blob: (ids, its id, its
    blob key, the blob's sound bytes)."""
    log = buffer.register_log(fake_sha("drive"), "drive.mcap", 1, split="train")
    ids = buffer.add(log.id, [make_sample(seed, size=SIZE) for seed in range(n)])
    bad = ids[2]
    key = stored_key(buffer, bad)
    sound = corrupt_blob(buffer, key)
    buffer.sample(64, rng=np.random.default_rng(0))  # 6 samples, 64 draws: the corrupt one is met
    assert buffer.stats().quarantined == 1
    return ids, bad, key, sound


def test_a_repaired_blob_is_released_and_its_sample_drawn_again(buffer: ReplayBuffer) -> None:
    ids, bad, key, sound = _quarantined(buffer)
    buffer.blobs.path(key).write_bytes(sound)  # the operator restores the blob from a backup
    seen: list[tuple[int, int | None]] = []
    report = buffer.release(lambda done, total: seen.append((done, total)))

    assert report.ok and report.released == [bad] and report.remaining == [] and report.x_star_dropped == []
    assert (report.quarantined, report.blobs_checked, seen[-1]) == (1, 1, (1, 1))
    stats = buffer.stats()
    assert stats.quarantined == 0 and stats.counters["released"] == 1 and stats.samples == len(ids)
    np.testing.assert_array_equal(buffer.get([bad]).x_full[0], codec.decode(sound)["x_full"])
    assert bad in buffer.sample(64, rng=np.random.default_rng(1)).ids
    check = buffer.check()  # slots, counters and trees still add up; nothing is named quarantined any more
    assert check.ok and check.quarantined == []
    again = buffer.release()  # nothing quarantined: nothing to do
    assert again.ok and (again.quarantined, again.released, again.blobs_checked) == (0, [], 0)


def test_a_blob_still_corrupt_stays_quarantined_and_is_named(buffer: ReplayBuffer) -> None:
    ids, bad, key, _ = _quarantined(buffer)
    report = buffer.release()

    assert not report.ok and report.released == [] and report.quarantined == 1
    assert report.remaining == [f"sample {bad}: blob {key[:12]} sha256 mismatch"]
    assert buffer.stats().quarantined == 1 and buffer.stats().counters["released"] == 0
    with pytest.raises(QuarantinedSampleError):
        buffer.get([bad])
    assert bad not in buffer.sample(64, rng=np.random.default_rng(1)).ids
    assert buffer.blobs.problem(key) == "sha256 mismatch"  # kept as found, for inspection
    assert buffer.check().ok


def test_release_frees_the_repaired_and_keeps_the_rest(buffer: ReplayBuffer) -> None:
    ids, bad, key, sound = _quarantined(buffer)
    other = ids[4]
    other_key = stored_key(buffer, other)
    corrupt_blob(buffer, other_key)
    buffer.quarantine_blob(other_key, "found corrupt by a read")
    buffer.blobs.path(key).write_bytes(sound)
    buffer.blobs.path(other_key).unlink()  # the other one is lost for good

    report = buffer.release()
    assert not report.ok and report.released == [bad]
    assert report.remaining == [f"sample {other}: blob {other_key[:12]} missing"]
    assert buffer.stats().quarantined == 1 and buffer.get(ids, skip_quarantined=True).ids == [
        i for i in ids if i != other
    ]


def test_a_sample_quarantined_for_its_pseudo_ground_truth_is_released_without_it(buffer: ReplayBuffer) -> None:
    """Before a corrupt pseudo ground truth was dropped instead, it quarantined its sample: such a sample is
    released (its own blob verifies), and its pseudo ground truth goes, stale for the next regeneration."""
    log = buffer.register_log(fake_sha("drive"), "drive.mcap", 1, split="train")
    ids = buffer.add(log.id, [make_sample(seed, size=SIZE) for seed in range(4)])
    sample_id = ids[1]
    buffer.set_pseudo_gt(sample_id, make_sample(9, size=SIZE).x_full, "s1")
    x_star_key = stored_key(buffer, sample_id, "x_star_key")
    corrupt_blob(buffer, x_star_key)
    with buffer.engine.begin() as conn:  # as the earlier read path left it
        conn.execute(
            update(SampleRow)
            .where(SampleRow.id == sample_id)
            .values(quarantined=f"blob {x_star_key[:12]} is corrupt (sha256 mismatch)")
        )

    report = buffer.release()
    assert report.ok and report.released == [sample_id] and report.x_star_dropped == [sample_id]
    batch = buffer.get([sample_id])
    assert not batch.has_x_star[0] and np.array_equal(batch.x_target[0], batch.x_full[0])
    assert sample_id in buffer.stale_ids("s1") and not buffer.blobs.exists(x_star_key)
    stats = buffer.stats()
    assert stats.quarantined == 0 and stats.x_star_bytes == 0 and stats.counters["x_star_corrupt"] == 1
    assert buffer.check().ok  # the byte counter lost the dropped x_star's bytes too
