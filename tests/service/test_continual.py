"""The policy pieces of a round that need no model: the promotion gate and the fixed validation subset."""

from __future__ import annotations

from service.continual import promotion_gate, validation_ids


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
