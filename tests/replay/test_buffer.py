"""ReplayBuffer behaviour on a real SQLite file and a real PostgreSQL database (fixture ``db_url``)."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import func, select

from replay.buffer import BufferConfig, ReplayBuffer, assign_split
from replay.db import make_engine
from replay.errors import (
    BlobError,
    CapacityError,
    DatabaseUnavailableError,
    EmptyBufferError,
    InvalidFieldError,
    InvalidSampleError,
    UnknownLogError,
    UnknownSampleError,
    UnknownStrategyError,
)
from replay.schema import SampleRow
from storage import local as local_store_module
from tests.replay.helpers import fake_sha, make_sample


def _rows(buffer: ReplayBuffer) -> int:
    with buffer.engine.connect() as conn:
        return int(conn.execute(select(func.count()).select_from(SampleRow)).scalar_one())


def test_register_log_is_idempotent_by_sha256(buffer: ReplayBuffer) -> None:
    first = buffer.register_log(fake_sha("a"), "../../etc/passwd", 123, path="/srv/x.mcap", world="grid")
    again = buffer.register_log(fake_sha("a"), "other-name.mcap", 999)
    assert again.id == first.id
    assert again.original_name == "../../etc/passwd"  # metadata only, kept as given
    assert (first.status, first.split, first.size_bytes, first.world) == ("queued", "train", 123, "grid")
    assert len(buffer.logs()) == 1
    with pytest.raises(InvalidFieldError):
        buffer.register_log("not-a-hash", "x", 1)


def test_a_designated_split_overrides_the_hash_and_a_bogus_one_is_refused(buffer: ReplayBuffer) -> None:
    sha = fake_sha("a")
    assert assign_split(sha, buffer.config.val_fraction, buffer.config.seed) == "train"
    assert buffer.register_log(sha, "a.mcap", 1, split="val").split == "val"
    assert buffer.register_log(sha, "a.mcap", 1, split="train").split == "val"  # fixed at first registration
    with pytest.raises(InvalidFieldError, match="split must be 'train' or 'val', got 'test'"):
        buffer.register_log(fake_sha("b"), "b.mcap", 1, split="test")
    assert [log.original_name for log in buffer.logs()] == ["a.mcap"]  # the refused log was not registered


def test_split_is_deterministic_and_val_logs_never_train(db_url: str, data_dir: Path) -> None:
    shas = [fake_sha(f"log{i}") for i in range(40)]
    expected = [assign_split(s, 0.3, seed=7) for s in shas]
    assert expected == [assign_split(s, 0.3, seed=7) for s in shas]
    many = [assign_split(fake_sha(f"x{i}"), 0.3, seed=7) for i in range(4000)]
    assert 0.27 < many.count("val") / len(many) < 0.33
    assert [assign_split(s, 0.3, seed=8) for s in shas] != expected  # the seed matters
    with ReplayBuffer(db_url, data_dir / "blobs", BufferConfig(val_fraction=0.3, seed=7)) as buf:
        records = [buf.register_log(s, f"{i}.mcap", 1) for i, s in enumerate(shas)]
        # The hash puts the first two in training; the second joins validation, which holds no log yet.
        assert expected[:2] == ["train", "train"]
        assert [r.split for r in records] == ["train", "val", *expected[2:]]
        val_log = next(r for r in records if r.split == "val")
        train_log = next(r for r in records if r.split == "train")
        val_ids = buf.add(val_log.id, [make_sample(i) for i in range(5)])
        train_ids = buf.add(train_log.id, [make_sample(i) for i in range(5, 10)])
        assert set(buf.ids(split="val")) == set(val_ids)
        rng = np.random.default_rng(0)
        for strategy in ("uniform", "recency", "prioritized", "balanced"):
            drawn = buf.sample(16, strategy, split="train", rng=rng)
            assert set(drawn.ids) <= set(train_ids)
            assert set(drawn.log_ids) == {train_log.id}


def test_add_roundtrip_metadata_and_idempotence(buffer: ReplayBuffer) -> None:
    log = buffer.register_log(fake_sha("a"), "drive.mcap", 10)
    samples = [make_sample(i) for i in range(6)]
    ids = buffer.add(log.id, samples)
    assert len(ids) == 6 and len(set(ids)) == 6
    assert buffer.add(log.id, samples[:3] + samples[:1]) == ids[:3] + ids[:1]
    assert _rows(buffer) == 6
    assert buffer.frame_indices(log.id) == set(range(6))
    assert buffer.ids(log_id=log.id) == sorted(ids)
    batch = buffer.get([ids[4], ids[1], ids[4]])
    assert batch.ids == [ids[4], ids[1], ids[4]]
    assert batch.x_past.shape == (3, 6, 64, 64) and batch.x_past.dtype == np.float32
    for b, i in enumerate([4, 1, 4]):
        # 254 quantisation levels: at most half a level off, and 0, 0.5, 1 exact.
        assert np.abs(batch.x_past[b] - samples[i].x_past).max() <= 0.5 / 254 + 1e-7
        assert np.abs(batch.x_full[b] - samples[i].x_full).max() <= 0.5 / 254 + 1e-7
        np.testing.assert_array_equal(batch.x_target[b], batch.x_full[b])  # no x_star yet
        np.testing.assert_array_equal(batch.trajectories[b], samples[i].trajectory)
        meta = batch.metas[b]
        assert (meta.log_name, meta.frame_index, meta.timestamp_ns) == ("drive.mcap", i, 1_000_000 * i)
        assert meta.pose_xy_yaw == pytest.approx(samples[i].meta.pose_xy_yaw)
        assert (meta.labels_source, meta.odometry) == ("labels", "kiss-icp")
    assert np.all(batch.x_past[:, 2] == np.round(batch.x_past[:, 2]))  # observed mask stays exactly 0/1
    stats = buffer.stats()
    assert (stats.samples, stats.counters["inserted"], stats.counters["duplicates"]) == (6, 6, 4)
    assert buffer.log(log.id).samples == 6


def test_same_arrays_at_another_frame_are_another_sample(buffer: ReplayBuffer) -> None:
    log = buffer.register_log(fake_sha("a"), "a", 1)
    ids = buffer.add(log.id, [make_sample(3, frame=1), make_sample(3, frame=2)])
    assert len(set(ids)) == 2
    assert buffer.stats().bytes == buffer.stats().sample_bytes
    buffer.close()


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda s: setattr(s, "x_past", s.x_past[:3]), "shape"),
        (lambda s: setattr(s, "x_full", s.x_full.astype(np.int32)), "floating"),
        (lambda s: s.x_past.__setitem__((0, 1, 1), np.nan), "NaN"),
        (lambda s: s.x_full.__setitem__((1, 1, 1), 3.0), r"\[0, 1\]"),
        (lambda s: setattr(s, "trajectory", np.full((4, 3), np.inf, np.float32)), "non-finite"),
        (lambda s: setattr(s, "x_past", np.zeros((6, 32, 32), np.float32)), "grid size"),
    ],
)
def test_bad_samples_raise_and_write_nothing(buffer: ReplayBuffer, mutate, message) -> None:  # type: ignore[no-untyped-def]
    log = buffer.register_log(fake_sha("a"), "a", 1)
    good = make_sample(1)
    bad = make_sample(2)
    mutate(bad)
    with pytest.raises(InvalidSampleError, match=message):
        buffer.add(log.id, [good, bad])
    assert _rows(buffer) == 0
    assert list(buffer.blobs.keys()) == []
    assert buffer.stats().counters["inserted"] == 0


def test_wrong_grid_size_for_the_buffer_is_refused(buffer: ReplayBuffer) -> None:
    log = buffer.register_log(fake_sha("a"), "a", 1)
    buffer.add(log.id, [make_sample(1, size=64)])
    with pytest.raises(InvalidSampleError, match="holds 64"):
        buffer.add(log.id, [make_sample(2, size=128)])
    assert _rows(buffer) == 1


def test_unknown_strategy_empty_split_unknown_ids(buffer: ReplayBuffer) -> None:
    log = buffer.register_log(fake_sha("a"), "a", 1)
    with pytest.raises(EmptyBufferError):
        buffer.sample(4)
    buffer.add(log.id, [make_sample(1)])
    with pytest.raises(UnknownStrategyError, match="lifo"):
        buffer.sample(4, strategy="lifo")
    with pytest.raises(EmptyBufferError):
        buffer.sample(4, split="val")
    with pytest.raises(UnknownSampleError):
        buffer.get([12345])
    with pytest.raises(UnknownLogError):
        buffer.add(999, [make_sample(2)])
    assert buffer.stats().counters["sample_calls"] == 0


def test_disk_full_while_writing_a_blob_commits_no_row(buffer: ReplayBuffer, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """ENOSPC injected into the local object store's os.write (a real tiny filesystem cannot be mounted here)."""
    log = buffer.register_log(fake_sha("a"), "a", 1)
    buffer.add(log.id, [make_sample(0)])
    calls = {"n": 0}
    real_write = os.write

    def failing_write(fd: int, data) -> int:  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] >= 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(fd, data)

    monkeypatch.setattr(local_store_module.os, "write", failing_write)
    with pytest.raises(BlobError, match="disk full"):
        buffer.add(log.id, [make_sample(i) for i in range(1, 5)])
    monkeypatch.undo()
    assert _rows(buffer) == 1
    report = buffer.check()
    assert report.ok and report.rows_checked == 1
    assert not any(p.name.startswith(".tmp-") for p in Path(buffer.blobs.root).rglob("*"))
    assert buffer.stats().samples == 1


def test_fifo_capacity_in_samples(db_url: str, data_dir: Path) -> None:
    with ReplayBuffer(
        db_url, data_dir / "blobs", BufferConfig(capacity_samples=10, eviction="fifo", val_fraction=0.0)
    ) as buf:
        log = buf.register_log(fake_sha("a"), "a", 1)
        all_ids = []
        for start in range(0, 25, 5):
            all_ids += buf.add(log.id, [make_sample(i) for i in range(start, start + 5)])
        assert buf.ids() == sorted(all_ids[-10:])
        assert buf.frame_indices(log.id) == set(range(15, 25))
        stats = buf.stats()
        assert (stats.samples, stats.counters["evicted"], stats.counters["inserted"]) == (10, 15, 25)
        assert len(list(buf.blobs.keys())) == 10  # evicted blobs deleted
        assert buf.check().ok


def test_capacity_in_bytes(db_url: str, data_dir: Path) -> None:
    with ReplayBuffer(db_url, data_dir / "probe", BufferConfig(val_fraction=0.0)) as probe:
        log = probe.register_log(fake_sha("a"), "a", 1)
        probe.add(log.id, [make_sample(0)])
        one = probe.stats().bytes
    budget = int(one * 4.5)
    with ReplayBuffer(db_url, data_dir / "blobs", BufferConfig(capacity_bytes=budget, val_fraction=0.0)) as buf:
        log = buf.register_log(fake_sha("a"), "a", 1)
        buf.add(log.id, [make_sample(i) for i in range(1, 13)])
        stats = buf.stats()
        assert stats.bytes <= budget
        assert 3 <= stats.samples <= 5
        assert stats.bytes == sum(
            p.stat().st_size for p in Path(buf.blobs.root).rglob("*") if p.is_file() and p.name[0] != "."
        )
        assert buf.check().ok
    with pytest.raises(CapacityError):
        ReplayBuffer(db_url, data_dir / "x", BufferConfig(capacity_samples=0))


def test_priorities_and_reservoir_state_survive_reopen(db_url: str, data_dir: Path) -> None:
    kwargs = {"capacity_samples": 5, "eviction": "reservoir", "val_fraction": 0.0}
    with ReplayBuffer(db_url, data_dir / "blobs", BufferConfig(**kwargs)) as buf:
        log = buf.register_log(fake_sha("a"), "a", 1)
        ids = buf.add(log.id, [make_sample(i) for i in range(5)])
        buf.update_priorities(ids, [0.0, 0.0, 0.0, 0.0, 100.0])
        buf.add(log.id, [make_sample(i) for i in range(5, 20)])
        before = buf.stats()
    with ReplayBuffer(db_url, data_dir / "blobs", BufferConfig(**kwargs)) as buf:
        after = buf.stats()
        assert after.counters == before.counters
        assert after.counters["reservoir_seen"] == 20
        assert after.counters["dropped"] + after.counters["evicted"] == 15
        assert (after.priority_max, after.priority_min) == (before.priority_max, before.priority_min)
        assert buf.check().ok


def test_pseudo_gt_becomes_target_and_stale_ids(buffer: ReplayBuffer) -> None:
    log = buffer.register_log(fake_sha("a"), "a", 1)
    ids = buffer.add(log.id, [make_sample(i) for i in range(4)])
    assert buffer.stale_ids("v1") == sorted(ids)
    star = np.full((6, 64, 64), 0.5, np.float32)
    star[0, :, :10] = 1.0
    buffer.set_pseudo_gt(ids[1], star, "v1")
    buffer.set_pseudo_gt(ids[2], star, "v0")
    assert buffer.stale_ids("v1") == sorted([ids[0], ids[2], ids[3]])
    batch = buffer.get([ids[1], ids[0]])
    np.testing.assert_array_equal(batch.x_target[0], star)
    assert list(batch.has_x_star) == [True, False]
    stats = buffer.stats()
    assert stats.pseudo_gt.versions == {"v1": 1, "v0": 1}
    assert stats.pseudo_gt.coverage == pytest.approx(0.5)
    assert stats.x_star_bytes > 0 and stats.bytes == stats.sample_bytes + stats.x_star_bytes
    with pytest.raises(InvalidSampleError):
        buffer.set_pseudo_gt(ids[0], np.full((6, 64, 64), np.nan, np.float32), "v1")
    with pytest.raises(UnknownSampleError):
        buffer.set_pseudo_gt(99999, star, "v1")
    assert buffer.check().ok


def test_update_log_fields(buffer: ReplayBuffer) -> None:
    log = buffer.register_log(fake_sha("a"), "a", 1)
    record = buffer.update_log(log.id, status="ok", frames=120, path_length_m=431.5, error=None)
    assert (record.status, record.frames, record.path_length_m) == ("ok", 120, 431.5)
    with pytest.raises(InvalidFieldError):
        buffer.update_log(log.id, status="exploded")
    with pytest.raises(InvalidFieldError):
        buffer.update_log(log.id, sha256="0" * 64)
    with pytest.raises(UnknownLogError):
        buffer.update_log(4242, status="ok")


def test_stats_values(buffer: ReplayBuffer) -> None:
    a = buffer.register_log(fake_sha("a"), "a.mcap", 1)
    b = buffer.register_log(fake_sha("b"), "b.mcap", 1)
    samples = [make_sample(i) for i in range(7)]
    buffer.add(a.id, samples[:4])
    buffer.add(b.id, samples[4:])
    buffer.sample(5, rng=np.random.default_rng(1))
    stats = buffer.stats()
    assert (stats.samples, stats.logs, stats.grid_size) == (7, 2, 64)
    assert {s.log_id: s.samples for s in stats.per_log} == {a.id: 4, b.id: 3}
    assert stats.per_split["train"].samples == 7 and stats.per_split["val"].samples == 0
    past = [s.observed_fraction("past") for s in samples]
    expected_hist = np.histogram(np.minimum(past, 0.999999), bins=10, range=(0, 1))[0].tolist()
    assert stats.observed.past == expected_hist
    assert stats.observed.full == [0] * 9 + [7]
    assert stats.counters["sampled"] == 5 and stats.times_sampled_total == 5
    assert stats.never_sampled >= 2
    # An unrecorded draw (holdout scoring) returns samples and leaves the statistics alone.
    assert len(buffer.sample(4, rng=np.random.default_rng(2), record=False).ids) == 4
    again = buffer.stats()
    assert (again.counters["sampled"], again.times_sampled_total, again.never_sampled) == (
        5,
        5,
        stats.never_sampled,
    )
    assert again.counters.get("sample_calls") == stats.counters.get("sample_calls")
    assert stats.bytes == sum(
        p.stat().st_size for p in Path(buffer.blobs.root).rglob("*") if p.is_file() and p.name[0] != "."
    )
    assert stats.oldest_age_s is not None and stats.oldest_age_s >= stats.newest_age_s >= 0


def test_check_finds_missing_and_corrupt_blobs_and_vacuum_sweeps_orphans(buffer: ReplayBuffer) -> None:
    log = buffer.register_log(fake_sha("a"), "a", 1)
    ids = buffer.add(log.id, [make_sample(i) for i in range(4)])
    with buffer.engine.connect() as conn:
        keys = dict(conn.execute(select(SampleRow.id, SampleRow.blob_key)).all())
    buffer.blobs.path(keys[ids[0]]).unlink()
    path = buffer.blobs.path(keys[ids[1]])
    data = bytearray(path.read_bytes())
    path.write_bytes(bytes(data[: len(data) // 2]))  # a torn blob
    orphan = buffer.blobs.put(b"not referenced by any row")
    report = buffer.check()
    assert not report.ok
    assert any(f"sample {ids[0]}" in p and "missing" in p for p in report.problems)
    assert any(f"sample {ids[1]}" in p and "sha256" in p for p in report.problems)
    assert report.orphan_blobs == 1 and report.rows_checked == 4
    swept = buffer.vacuum()
    assert swept.orphans_removed == 1 and not buffer.blobs.exists(orphan.key)
    with pytest.raises(BlobError):
        buffer.get([ids[0]])


def test_unreachable_database_names_url_without_password(data_dir: Path) -> None:
    url = "postgresql+psycopg://robot:hunter2@127.0.0.1:1/pwm"
    with pytest.raises(DatabaseUnavailableError) as info:
        ReplayBuffer(url, data_dir / "blobs")
    assert "127.0.0.1:1/pwm" in str(info.value) and "hunter2" not in str(info.value)
    with pytest.raises(DatabaseUnavailableError):
        make_engine("sqlite:////proc/definitely/not/here.db")
