"""The policy pieces of a round that need no model: the promotion gate and the fixed validation subset."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from perception.sample import BevSample
from replay.buffer import BufferConfig, ReplayBuffer
from service.continual import ReplayMixSource, promotion_gate, validation_ids
from service.errors import NotFoundError
from tests.replay.helpers import fake_sha, make_sample


def test_gate_promotes_within_the_margin_and_rejects_beyond_it() -> None:
    current = {"mean_unobserved@8": 40.0, "mean_all@8": 70.0}
    assert promotion_gate({"mean_unobserved@8": 39.5, "mean_all@8": 70.2}, current, 1.0).promote
    rejected = promotion_gate({"mean_unobserved@8": 38.5, "mean_all@8": 72.0}, current, 1.0)
    assert not rejected.promote and "mean_unobserved@8 38.50 < 40.00" in rejected.reason
    # The second guard: better on unobserved cells cannot buy a worse seen world.
    assert not promotion_gate({"mean_unobserved@8": 45.0, "mean_all@8": 60.0}, current, 1.0).promote


def test_gate_without_a_current_model_or_metric_promotes() -> None:
    assert promotion_gate({"mean_unobserved@8": 1.0}, None, 1.0).promote
    assert promotion_gate({"mean_unobserved@8": 1.0}, {"mean_unobserved@8": None}, 1.0).promote
    undefined = promotion_gate({"mean_unobserved@8": None}, {"mean_unobserved@8": 10.0}, 1.0)
    assert not undefined.promote and "undefined" in undefined.reason


def test_validation_subset_is_fixed_and_evenly_spread() -> None:
    ids = list(range(100, 200))
    picked = validation_ids(ids[::-1], 10)
    assert picked == validation_ids(ids, 10)
    assert picked[0] == 100 and picked[-1] == 199 and len(set(picked)) == 10
    assert validation_ids([5, 3, 4], 10) == [3, 4, 5]


def test_replay_mix_draws_its_share_from_the_new_samples(data_dir: Path, sqlite_url: str) -> None:
    with ReplayBuffer(sqlite_url, data_dir / "blobs", BufferConfig(val_fraction=0.0)) as buffer:
        old_log = buffer.register_log(fake_sha("old"), "old.mcap", 1).id
        new_log = buffer.register_log(fake_sha("new"), "new.mcap", 1).id
        old = buffer.add(old_log, [make_sample(i, frame=i) for i in range(12)])
        new = buffer.add(new_log, [make_sample(100 + i, frame=i) for i in range(4)])
        source = ReplayMixSource(buffer, new, new_fraction=0.25, seed=3)
        assert source.split_counts(8) == (2, 6)
        drawn = [i for _ in range(20) for i in source.next_batch(8).ids]
        from_new = sum(i in set(new) for i in drawn)
        # 2 of every 8 come from the new samples for sure; replay (uniform over all 16) adds about a quarter more.
        assert from_new >= 40 and set(drawn) <= set(old) | set(new)
        assert (source.drawn_new, source.drawn_replay) == (40, 120)
        only_new = ReplayMixSource(buffer, new, new_fraction=1.0, seed=3).next_batch(8)
        assert set(only_new.ids) <= set(new) and only_new.x_past.shape == (8, 6, 64, 64)
        assert ReplayMixSource(buffer, [], new_fraction=1.0).split_counts(8) == (0, 8)  # nothing new: all replay


def _with_source(seed: int, source: str, frame: int) -> BevSample:
    sample = make_sample(seed, frame=frame)
    version = "rl-test" if source == "learned" else None
    return replace(sample, meta=replace(sample.meta, labels_source=source, labeller_version=version))


def test_a_buffer_of_mixed_label_sources_trains_with_the_configured_weights(data_dir: Path, sqlite_url: str) -> None:
    with ReplayBuffer(sqlite_url, data_dir / "blobs", BufferConfig(val_fraction=0.0)) as buffer:
        ids: dict[str, list[int]] = {}
        for k, source in enumerate(("labels", "learned", "geometric")):
            log_id = buffer.register_log(fake_sha(source), f"{source}.mcap", 1).id
            ids[source] = buffer.add(log_id, [_with_source(10 * k + i, source, i) for i in range(6)])
        weights = {"labels": 1.0, "learned": 0.5, "geometric": 0.0}
        source = ReplayMixSource(buffer, [], new_fraction=0.0, seed=4, source_weights=weights)
        by_id = {i: s for s, group in ids.items() for i in group}
        drawn: list[str] = []
        for _ in range(15):
            batch = source.next_batch(8)
            assert batch.weights is not None and len(batch.ids) == 8
            for sample_id, w in zip(batch.ids, batch.weights, strict=True):
                drawn.append(by_id[sample_id])
                assert w == weights[by_id[sample_id]]  # the source's weight is the sample's loss weight
        assert "geometric" not in drawn  # weight 0: left out of training
        assert {"labels", "learned"} <= set(drawn)
        plain = ReplayMixSource(buffer, [], new_fraction=0.0, seed=4).next_batch(8)
        assert plain.weights is None  # no weights set: an unweighted mean, as before
        only_geometric = ReplayMixSource(buffer, ids["geometric"], new_fraction=1.0, seed=4, source_weights=weights)
        with pytest.raises(NotFoundError, match="positive weight"):
            only_geometric.next_batch(4)
