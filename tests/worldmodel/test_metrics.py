"""Road IoU and the Table 3 layout, on hand-made maps whose IoU is known."""

from __future__ import annotations

import numpy as np
import pytest

from perception.grid import N_CHANNELS, Channel
from worldmodel.metrics import (
    BASELINES,
    Table3Accumulator,
    evaluate_samples,
    nearest_observed_road,
    observed_agreement,
    past_only_road,
    road_iou,
    sample_counts_up_to,
)


def _state(road: np.ndarray, seen: np.ndarray) -> np.ndarray:
    s = np.zeros((N_CHANNELS, *road.shape), dtype=np.float32)
    s[Channel.ROAD] = np.where(seen, road.astype(np.float32), 0.5)
    s[Channel.OBSERVED] = seen
    return s


def test_road_iou_counts_only_the_region() -> None:
    target = np.zeros((4, 4), bool)
    target[0, :] = True  # 4 road cells
    pred = np.zeros((4, 4), np.float32)
    pred[0, :2] = 0.9  # 2 right
    pred[1, 0] = 0.8  # 1 wrong
    everywhere = np.ones((4, 4), bool)
    assert road_iou(pred, target, everywhere) == pytest.approx(2 / 5)
    top = np.zeros((4, 4), bool)
    top[0] = True
    assert road_iou(pred, target, top) == pytest.approx(2 / 4)
    assert np.isnan(road_iou(np.zeros((4, 4)), np.zeros((4, 4), bool), everywhere))
    assert road_iou(np.stack([pred, pred]), target, everywhere).shape == (2,)


def test_threshold_is_strictly_above_one_half() -> None:
    target = np.ones((2, 2), bool)
    assert road_iou(np.full((2, 2), 0.5), target, np.ones((2, 2), bool)) == 0.0


def _toy() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    road = np.zeros((8, 8), bool)
    road[:, 3:5] = True
    past_seen = np.zeros((8, 8), bool)
    past_seen[:4] = True
    full = _state(road, np.ones((8, 8), bool))
    past = _state(road, past_seen)
    # Sample 0 is perfect; sample 1 misses the unobserved half of the road.
    good = road.astype(np.float32)
    half = good.copy()
    half[4:] = 0.0
    samples = np.stack([half, good, half, half])[:, None].repeat(2, axis=1)
    return samples, past, full


def test_table3_mean_and_best_of_n_on_a_known_case() -> None:
    samples, past, full = _toy()
    table = evaluate_samples([samples], [past], [full], ns=(1, 2, 4))
    # All regions: half = 8/16, good = 1. Unobserved: half = 0, good = 1.
    assert table.value("mean_all", 1) == pytest.approx(50.0)
    assert table.value("best_all", 2) == pytest.approx(100.0)
    assert table.value("mean_all", 2) == pytest.approx(75.0)
    assert table.value("mean_unobserved", 4) == pytest.approx(25.0)
    assert table.value("best_unobserved", 1) == pytest.approx(0.0)
    assert table.value("best_unobserved", 4) == pytest.approx(100.0)
    assert table.n_states == 1
    text = table.as_text()
    assert "Mean (all regions)" in text and "Best (unob. only)" in text
    assert table.as_dict()["rows"]["best_all"] == [50.0, 100.0, 100.0]


def test_best_is_never_below_mean_and_too_few_samples_leave_a_gap() -> None:
    rng = np.random.default_rng(0)
    _, past, full = _toy()
    samples = rng.random((4, 2, 8, 8)).astype(np.float32)
    table = evaluate_samples([samples], [past], [full], ns=(1, 2, 4, 8))
    for n in (1, 2, 4):
        assert table.value("best_all", n) >= table.value("mean_all", n)  # type: ignore[operator]
    assert table.value("mean_all", 8) is None
    assert "-" in table.as_text()


def test_deterministic_baseline_stands_for_every_n_and_truth_rows_appear() -> None:
    samples, past, full = _toy()
    acc = Table3Accumulator((1, 4, 32))
    acc.add(samples[1:2], past, full, truth=full, deterministic=True)
    table = acc.table()
    assert table.rows["mean_all"] == [100.0, 100.0, 100.0]
    assert table.rows["best_unobserved"] == [100.0, 100.0, 100.0]
    assert table.rows["truth_mean_unobserved"] == [100.0, 100.0, 100.0]


def test_table_columns_are_the_powers_of_two_a_run_can_fill() -> None:
    assert sample_counts_up_to(1) == (1,)
    assert sample_counts_up_to(3) == (1, 2)
    assert sample_counts_up_to(32) == (1, 2, 4, 8, 16, 32)
    assert sample_counts_up_to(64) == (1, 2, 4, 8, 16, 32, 64)
    with pytest.raises(ValueError, match="at least one sample"):
        sample_counts_up_to(0)


def test_nearest_observed_cell_copies_the_closest_observed_road_value() -> None:
    # Observed: the left column (road 0.8) and the right column (road 0.2) of a 3 x 6 grid.
    road = np.zeros((3, 6), np.float32)
    road[:, 0], road[:, 5] = 0.8, 0.2
    seen = np.zeros((3, 6), bool)
    seen[:, 0] = seen[:, 5] = True
    filled = nearest_observed_road(_state(road, seen))
    expected = np.array([[0.8, 0.8, 0.8, 0.2, 0.2, 0.2]] * 3, np.float32)
    np.testing.assert_array_equal(filled, expected)
    # One observed cell in a corner: every cell takes its value, whatever the distance.
    corner = np.zeros((4, 4), bool)
    corner[3, 3] = True
    np.testing.assert_array_equal(
        nearest_observed_road(_state(np.full((4, 4), 0.9), corner)), np.full((4, 4), 0.9, np.float32)
    )
    # Nearest by Euclidean distance: (0, 3) is 3 cells from (0, 0) but sqrt(5) from (2, 4).
    two = np.zeros((3, 5), bool)
    two[0, 0] = two[2, 4] = True
    values = np.zeros((3, 5), np.float32)
    values[0, 0], values[2, 4] = 1.0, 0.0
    assert nearest_observed_road(_state(values, two))[0, 3] == 0.0
    assert nearest_observed_road(_state(values, two))[0, 1] == 1.0
    # Nothing observed: nothing is road.
    none_seen = np.zeros((3, 3), bool)
    assert not nearest_observed_road(_state(np.ones((3, 3)), none_seen)).any()


def test_past_only_keeps_the_observed_road_and_calls_the_rest_not_road() -> None:
    road = np.ones((2, 3), np.float32)
    seen = np.array([[True, False, True], [False, False, True]])
    np.testing.assert_array_equal(past_only_road(_state(road, seen)), seen.astype(np.float32))


def test_baselines_on_a_straight_road_seen_half_way() -> None:
    # The toy road runs straight down; the past saw its top half. Copying the nearest observed cell continues it
    # exactly; "past only" finds none of the unobserved road.
    _, past, full = _toy()
    tables = {}
    for name, (_, complete) in BASELINES.items():
        acc = Table3Accumulator((1, 8))
        acc.add(complete(past)[None], past, full, deterministic=True)
        tables[name] = acc.table()
    assert tables["nearest_observed"].rows["mean_unobserved"] == [100.0, 100.0]
    assert tables["past_only"].rows["best_unobserved"] == [0.0, 0.0]
    assert tables["past_only"].value("mean_all", 8) == pytest.approx(50.0)


def test_observed_agreement_counts_only_observed_cells_and_averages_over_samples() -> None:
    road = np.zeros((4, 4), bool)
    road[0, :] = True  # the given road: the top row
    seen = np.zeros((4, 4), bool)
    seen[:2, :] = True  # 8 observed cells: 4 road, 4 not road
    past = _state(road, seen)
    exact = np.where(road, 0.9, 0.1).astype(np.float32)
    two_wrong = exact.copy()
    two_wrong[0, 0] = 0.5  # road given, not road sampled (the threshold is strictly above one half)
    two_wrong[1, 3] = 0.7  # not road given, road sampled
    unobserved_noise = exact.copy()
    unobserved_noise[2:, :] = 1.0 - unobserved_noise[2:, :]  # whatever a sample draws where nothing was seen
    samples = np.stack([exact, two_wrong, unobserved_noise])
    assert observed_agreement(samples, past) == pytest.approx((1.0 + 6 / 8 + 1.0) / 3)
    # (N, 2, H, W) samples: the road channel is scored, the intensity channel ignored.
    with_intensity = np.stack([samples, np.ones_like(samples)], axis=1)
    assert observed_agreement(with_intensity, past) == pytest.approx((1.0 + 6 / 8 + 1.0) / 3)
    assert observed_agreement(samples[:1], past) == 1.0
    assert observed_agreement(1.0 - samples[:1], past) == 0.0
    assert observed_agreement(samples, _state(road, np.zeros((4, 4), bool))) is None
