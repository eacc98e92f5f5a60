"""Augmentation keeps every channel and every state of a stack aligned, and keeps road values exact."""

from __future__ import annotations

import numpy as np
import pytest

from perception.augment import AugmentParams, augment, max_shift_cells
from perception.grid import UNSEEN_ROAD, Channel, GridSpec, empty_state

CELL_M = 80.0 / 64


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
        out = augment(stack, np.random.default_rng(seed), params, cell_m=CELL_M)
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
    a = augment(stack, np.random.default_rng(3), cell_m=CELL_M)
    b = augment(stack, np.random.default_rng(3), cell_m=CELL_M)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, stack)


def test_rot90_only_is_an_exact_rotation() -> None:
    stack = _stack()
    params = AugmentParams(max_rotation_deg=0, max_translation_m=0, max_zoom=0, warp_strength_m=0, intensity=False)
    out = augment(stack, np.random.default_rng(1), params, cell_m=CELL_M)
    assert any(np.array_equal(out, np.rot90(stack, k, axes=(-2, -1))) for k in range(4))


def test_intensity_scaling_stays_on_road_and_in_range() -> None:
    stack = _stack()
    params = AugmentParams(
        max_rotation_deg=0,
        max_translation_m=0,
        max_zoom=0,
        warp_strength_m=0,
        rot90=False,
        intensity=True,
        max_intensity_scale=0.5,
    )
    out = augment(stack, np.random.default_rng(7), params, cell_m=CELL_M)
    assert np.array_equal(out[:, Channel.ROAD], stack[:, Channel.ROAD])
    assert np.array_equal(out[:, Channel.INTENSITY] > 0, stack[:, Channel.INTENSITY] > 0)
    assert out[:, Channel.INTENSITY].max() <= 1.0


def test_single_state_and_bad_shapes() -> None:
    single = _stack()[1]
    assert augment(single, np.random.default_rng(0), cell_m=CELL_M).shape == single.shape
    with pytest.raises(ValueError):
        augment(np.zeros((2, 6, 8, 4), np.float32), np.random.default_rng(0), cell_m=CELL_M)


def _dot_state(size: int) -> np.ndarray:
    """One observed road cell at the centre of a ``size`` grid, everything else unseen."""
    state = empty_state(GridSpec(size, 80.0))
    state[Channel.OBSERVED, size // 2, size // 2] = 1.0
    state[Channel.ROAD, size // 2, size // 2] = 0.9
    return state


@pytest.mark.parametrize("size", [64, 128, 256])
def test_translation_range_is_the_same_in_metres_at_every_grid_size(size: int) -> None:
    """Only a shift (no rotation, zoom, warp or 90° turns): the observed cell moves by at most 5 m in each axis,
    and over many draws it reaches close to 5 m, whatever the grid's resolution."""
    extent = 80.0
    cell_m = extent / size
    params = AugmentParams(
        max_rotation_deg=0, max_translation_m=5.0, max_zoom=0, warp_strength_m=0, rot90=False, intensity=False
    )
    assert max_shift_cells(params, cell_m)[0] == pytest.approx(5.0 * size / extent)
    state = _dot_state(size)
    shifts = []
    for seed in range(60):
        out = augment(state, np.random.default_rng(seed), params, cell_m=cell_m)
        rows, cols = np.nonzero(out[Channel.OBSERVED] > 0.5)
        assert len(rows) == 1  # nearest neighbour: the one cell moves, it is not smeared
        shifts.append(max(abs(rows[0] - size // 2), abs(cols[0] - size // 2)) * cell_m)
    assert max(shifts) <= 5.0 + cell_m  # rounding to the nearest cell
    assert max(shifts) >= 3.5  # the range is used, not shrunk to a few cells


@pytest.mark.parametrize("size", [64, 128, 256])
def test_warp_range_is_the_same_in_metres_at_every_grid_size(size: int) -> None:
    """Warp alone: no cell moves further than the quadratic bend's bound (3 terms of at most the strength each)."""
    cell_m = 80.0 / size
    params = AugmentParams(
        max_rotation_deg=0, max_translation_m=0, max_zoom=0, warp_strength_m=2.0, rot90=False, intensity=False
    )
    state = empty_state(GridSpec(size, 80.0))
    rows_id, cols_id = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    # Encode each cell's row and column in two channels so the source of every output cell can be read back.
    state[Channel.INTENSITY] = (rows_id + 1) / (size + 1)
    state[Channel.ELEVATION] = (cols_id + 1) / (size + 1)
    state[Channel.OBSERVED] = 1.0
    moved = []
    for seed in range(5):
        out = augment(state, np.random.default_rng(seed), params, cell_m=cell_m)
        inside = out[Channel.OBSERVED] > 0.5
        src_r = np.rint(out[Channel.INTENSITY] * (size + 1) - 1)
        src_c = np.rint(out[Channel.ELEVATION] * (size + 1) - 1)
        moved.append(float(np.max(np.hypot(src_r - rows_id, src_c - cols_id)[inside])) * cell_m)
    assert max(moved) <= np.hypot(3 * 2.0, 3 * 2.0) + 2 * cell_m
    assert max(moved) >= 1.0  # the warp moved something by a physical distance, at every resolution
