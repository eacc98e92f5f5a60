"""Reliability bins, expected calibration error, the temperature fit and the recorded temperature
(worldmodel.calibration)."""

import numpy as np
import pytest

from worldmodel.calibration import fit_temperature, near_road, read_temperature, reliability
from worldmodel.uncertainty import calibrated_probability


def test_a_calibrated_predictor_has_near_zero_ece_and_an_overconfident_one_does_not() -> None:
    rng = np.random.default_rng(0)
    p = rng.uniform(0, 1, 200_000)
    truth = rng.uniform(0, 1, p.size) < p
    assert reliability(p, truth).ece < 0.01
    sharpened = calibrated_probability(p, 0.3)  # logits x 3.3: far too sure
    assert reliability(sharpened, truth).ece > 0.1


def test_bins_hold_counts_means_and_shares() -> None:
    rel = reliability(np.array([0.05, 0.05, 0.95, 1.0]), np.array([False, True, True, True]), bins=10)
    assert rel.counts.tolist() == [2, 0, 0, 0, 0, 0, 0, 0, 0, 2]
    assert rel.share_true[0] == pytest.approx(0.5) and rel.mean_predicted[9] == pytest.approx(0.975)
    assert np.isnan(rel.share_true[4])
    assert rel.ece == pytest.approx(0.5 * 0.45 + 0.5 * 0.025)


@pytest.mark.parametrize("objective", ["log_loss", "brier", "ece"])
def test_the_fit_undoes_a_known_temperature(objective: str) -> None:
    rng = np.random.default_rng(1)
    p = rng.uniform(0.01, 0.99, 100_000)
    truth = rng.uniform(0, 1, p.size) < p
    overconfident = calibrated_probability(p, 0.5)  # logits doubled
    assert fit_temperature(overconfident, truth, objective) == pytest.approx(2.0, rel=0.15)  # type: ignore[arg-type]


def test_near_road_reaches_the_given_distance() -> None:
    road = np.zeros((1, 21), bool)
    road[0, 10] = True
    near = near_road(road, cell_m=1.0, within_m=5.0)
    assert near[0].nonzero()[0].tolist() == list(range(5, 16))
    assert not near_road(np.zeros((3, 3), bool), 1.0, 5.0).any()


def test_a_checkpoint_without_a_temperature_reads_one() -> None:
    assert read_temperature({"step": 3}) == 1.0
    assert read_temperature({"calibration": {"temperature": 1.7}}) == 1.7
    for bad in (0, -1.0, "2", True, float("nan")):
        assert read_temperature({"calibration": {"temperature": bad}}) == 1.0
