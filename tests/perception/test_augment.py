"""Augmentation keeps every channel and every state of a stack aligned, and keeps road values exact."""

from __future__ import annotations

import numpy as np
import pytest

from perception.augment import AugmentParams, augment
from perception.grid import UNSEEN_ROAD, Channel, GridSpec, empty_state


def _stack() -> np.ndarray:
    """past and full of a cross-shaped road; every channel carries the same cell id pattern where observed."""
    grid = GridSpec(64, 80.0)
    full = empty_state(grid)
    road = np.zeros((64, 64), bool)
    road[28:36, :] = True
    road[:, 20:26] = True
    observed = np.zeros((64, 64), bool)
    observed[10:60, 5:50] = True
    full[Channel.OBSERVED] = observed
    full[Channel.ROAD] = np.where(observed, np.where(road, 0.9, 0.1), UNSEEN_ROAD)
    full[Channel.INTENSITY] = np.where(observed & road, 0.3, 0.0)
    full[Channel.DYNAMIC] = np.where(observed, 0.25, 0.0)
    past = full.copy()
    past[:, :, 30:] = empty_state(grid)[:, :, 30:]
    return np.stack([past, full])


def test_geometry_is_identical_on_all_channels_and_states() -> None:
    stack = _stack()
    params = AugmentParams(intensity=False)
    for seed in range(5):
        out = augment(stack, np.random.default_rng(seed), params)
        assert out.shape == stack.shape and out.dtype == np.float32
        observed = out[:, Channel.OBSERVED] > 0.5
        # Road values only ever come from the input set: nearest neighbour, no blending.
        assert set(np.unique(out[:, Channel.ROAD])) <= {0.1, 0.5, 0.9} | {np.float32(0.1), np.float32(0.9)}
        assert np.all(out[:, Channel.ROAD][~observed] == UNSEEN_ROAD)
        assert np.array_equal(out[:, Channel.DYNAMIC] > 0, observed)  # channels moved together
        assert np.array_equal(out[:, Channel.INTENSITY] > 0, observed & (out[:, Channel.ROAD] > 0.5))
        assert not np.any(observed[0] & ~observed[1])  # past stays inside full


def test_same_seed_same_result_and_transform_changes_the_state() -> None:
    stack = _stack()
    a = augment(stack, np.random.default_rng(3))
    b = augment(stack, np.random.default_rng(3))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, stack)


def test_rot90_only_is_an_exact_rotation() -> None:
    stack = _stack()
    params = AugmentParams(
        max_rotation_deg=0, max_translation_cells=0, max_zoom=0, warp_strength_cells=0, intensity=False
    )
    out = augment(stack, np.random.default_rng(1), params)
    assert any(np.array_equal(out, np.rot90(stack, k, axes=(-2, -1))) for k in range(4))


def test_intensity_scaling_stays_on_road_and_in_range() -> None:
    stack = _stack()
    params = AugmentParams(
        max_rotation_deg=0,
        max_translation_cells=0,
        max_zoom=0,
        warp_strength_cells=0,
        rot90=False,
        intensity=True,
        max_intensity_scale=0.5,
    )
    out = augment(stack, np.random.default_rng(7), params)
    assert np.array_equal(out[:, Channel.ROAD], stack[:, Channel.ROAD])
    assert np.array_equal(out[:, Channel.INTENSITY] > 0, stack[:, Channel.INTENSITY] > 0)
    assert out[:, Channel.INTENSITY].max() <= 1.0


def test_single_state_and_bad_shapes() -> None:
    single = _stack()[1]
    assert augment(single, np.random.default_rng(0)).shape == single.shape
    with pytest.raises(ValueError):
        augment(np.zeros((2, 6, 8, 4), np.float32), np.random.default_rng(0))
