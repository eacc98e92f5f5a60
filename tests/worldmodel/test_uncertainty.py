"""Per-cell and per-state uncertainty of sampled worlds (worldmodel.uncertainty)."""

import numpy as np
import pytest

from worldmodel.uncertainty import (
    binary_entropy,
    calibrated_probability,
    cell_uncertainty,
    mutual_information,
    state_uncertainty,
)


def test_equal_samples_have_zero_spread_and_sure_ones_zero_entropy() -> None:
    sure = np.zeros((8, 4, 4), np.float32)
    sure[:, :2] = 1.0
    u = cell_uncertainty(sure)
    assert np.all(u.std == 0.0)
    assert np.all(u.entropy == 0.0)
    np.testing.assert_array_equal(u.mean, sure[0])


def test_disagreeing_samples_are_uncertain() -> None:
    road = np.zeros((4, 2, 2), np.float32)
    road[:2, 0, 0] = 1.0  # half the samples say road in one cell
    u = cell_uncertainty(road)
    assert u.std[0, 0] == pytest.approx(0.5)
    assert u.entropy[0, 0] == pytest.approx(1.0, abs=1e-5)
    assert u.entropy[1, 1] == 0.0 and u.std[1, 1] == 0.0


def test_entropy_is_symmetric_and_peaks_at_one_half() -> None:
    p = np.array([0.0, 0.1, 0.5, 0.9, 1.0])
    h = binary_entropy(p)
    assert h[2] == pytest.approx(1.0, abs=1e-5)
    assert h[1] == pytest.approx(h[3], abs=1e-6)
    assert h[1] == pytest.approx(0.469, abs=1e-3)
    assert h[0] == 0.0 and h[4] == 0.0


def test_temperature_one_is_identity_and_above_one_softens() -> None:
    p = np.array([0.05, 0.3, 0.5, 0.8], np.float32)
    np.testing.assert_allclose(calibrated_probability(p, 1.0), p, atol=1e-6)
    soft = calibrated_probability(p, 2.0)
    assert np.all(np.abs(soft - 0.5) <= np.abs(p - 0.5) + 1e-7)
    assert soft[2] == pytest.approx(0.5)
    with pytest.raises(ValueError):
        calibrated_probability(p, 0.0)


def test_state_uncertainty_reads_only_unobserved_cells() -> None:
    entropy = np.array([[1.0, 0.0], [0.5, 0.25]], np.float32)
    observed = np.array([[True, False], [False, True]])
    assert state_uncertainty(entropy, observed) == pytest.approx(0.25)
    assert state_uncertainty(entropy, np.ones((2, 2), bool)) == 0.0


def test_bad_shapes_are_refused() -> None:
    with pytest.raises(ValueError):
        cell_uncertainty(np.zeros((4, 4), np.float32))


def test_mutual_information_is_zero_when_samples_agree_however_unsure() -> None:
    agree = np.full((6, 3, 3), 0.5, np.float32)  # every sample a coin flip: entropy 1, no disagreement
    agree[:, 0] = 0.2
    agree[:, 1] = 1.0
    mi = mutual_information(agree)
    assert mi.shape == (3, 3) and mi.dtype == np.float32
    np.testing.assert_allclose(mi, 0.0, atol=1e-5)
    assert cell_uncertainty(agree).entropy[2, 0] == pytest.approx(1.0, abs=1e-5)


def test_mutual_information_is_positive_where_samples_disagree() -> None:
    road = np.zeros((4, 1, 3), np.float32)
    road[:2, 0, 0] = 1.0  # half sure of road, half sure of none: the most disagreement there is, 1 bit
    road[:, 0, 1] = [0.4, 0.6, 0.4, 0.6]  # mild disagreement: a little
    mi = mutual_information(road)
    assert mi[0, 0] == pytest.approx(1.0, abs=1e-4)
    assert 0.0 < mi[0, 1] < 0.05
    assert mi[0, 2] == 0.0
    assert np.all(mi <= cell_uncertainty(road).entropy + 1e-6)  # never above the entropy of the mean
    with pytest.raises(ValueError):
        mutual_information(np.zeros((4, 4), np.float32))
