"""How typical a log is among others (perception.log_density): the where-next ranking's density term."""

import numpy as np
import pytest

from perception.grid import N_CHANNELS, Channel
from perception.log_density import HISTOGRAM_BINS, densities, density_factor, road_intensity_histogram


def test_the_histogram_counts_observed_road_cells_by_intensity_only() -> None:
    past = np.zeros((N_CHANNELS, 4, 4), np.float32)
    past[Channel.ROAD] = 0.5  # unseen
    past[Channel.ROAD, 0] = 0.9  # a row of road ...
    past[Channel.OBSERVED, 0, :3] = 1.0  # ... of which 3 cells were observed
    past[Channel.INTENSITY, 0] = [0.05, 0.95, 1.0, 0.95]
    past[Channel.ROAD, 1] = 0.1  # observed off-road cells do not count
    past[Channel.OBSERVED, 1] = 1.0
    counts = road_intensity_histogram(past)
    assert counts.shape == (HISTOGRAM_BINS,) and counts.sum() == 3
    assert counts[0] == 1 and counts[-1] == 2


def test_an_outlier_is_least_dense_and_alike_logs_are_fully_dense() -> None:
    dim = np.array([0, 5, 10, 0, 0, 0, 0, 0], float)
    bright = np.array([0, 0, 0, 0, 0, 0, 3, 9], float)
    d = densities([dim, 2 * dim, dim, bright])
    assert d[:3] == pytest.approx(2 / 3)  # alike each other (cosine 1), unlike the bright one (cosine 0)
    assert d[3] == 0.0
    assert densities([dim, dim]) == pytest.approx([1.0, 1.0])


def test_edge_cases_alone_empty_and_the_factor() -> None:
    assert densities([np.ones(HISTOGRAM_BINS)]).tolist() == [1.0]  # nothing to be unlike
    assert densities([]).shape == (0,)
    nothing = np.zeros(HISTOGRAM_BINS)  # a log with no observed road cell: unlike every other
    assert densities([np.ones(HISTOGRAM_BINS), nothing, np.ones(HISTOGRAM_BINS)]) == pytest.approx([0.5, 0.0, 0.5])
    assert density_factor(0.0, 0.0) == 1.0 and density_factor(0.3, 0.0) == 1.0
    assert density_factor(0.25, 0.5) == pytest.approx(0.5)
    assert density_factor(0.0, 1.0) == 0.0
