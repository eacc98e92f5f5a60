"""Thresholds, masks and the masked reduction of the structure target; input checks and the future half."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from perception.grid import Channel, GridSpec, empty_state
from worldmodel.errors import InvalidStateError
from worldmodel.pseudo_gt.targets import (
    check_states,
    confident_observed,
    future_half_state,
    masked_mean,
    model_input,
    road_target,
    structure_loss,
)


def test_road_above_075_is_road_below_025_is_not_and_between_is_masked() -> None:
    road = torch.tensor([0.0, 0.2499, 0.25, 0.5, 0.75, 0.7501, 1.0])
    target, mask = road_target(road)
    assert target.tolist() == [0, 0, 0, 0, 0, 1, 1]
    assert mask.tolist() == [1, 1, 0, 0, 0, 1, 1]


def test_masked_mean_divides_by_mask_sum_plus_one() -> None:
    loss = torch.tensor([1.0, 2.0, 3.0, 4.0])
    mask = torch.tensor([1.0, 0.0, 1.0, 0.0])
    assert masked_mean(loss, mask).item() == pytest.approx((1.0 + 3.0) / 3.0)
    assert masked_mean(loss, torch.zeros(4)).item() == 0.0


@pytest.mark.parametrize("kind", ["bce", "l2"])
def test_structure_loss_ignores_masked_cells_only(kind: str) -> None:
    road = torch.tensor([[0.9, 0.5, 0.1, 0.6]])
    pred = torch.tensor([[0.7, 0.3, 0.2, 0.4]])
    base = structure_loss(pred, road, kind).item()
    masked_changed = pred.clone()
    masked_changed[0, 1] = 0.99  # road 0.5: unknown
    masked_changed[0, 3] = 0.01  # road 0.6: ambiguous
    assert structure_loss(masked_changed, road, kind).item() == pytest.approx(base)
    kept_changed = pred.clone()
    kept_changed[0, 0] = 0.1  # confident road predicted as not-road: worse
    assert structure_loss(kept_changed, road, kind).item() > base + 0.1
    if kind == "l2":
        assert base == pytest.approx(((0.7 - 1) ** 2 + (0.2 - 0) ** 2) / 3)


def _state(road: list[float], observed: list[float]) -> torch.Tensor:
    state = torch.zeros(6, 1, len(road))
    state[Channel.ROAD, 0] = torch.tensor(road)
    state[Channel.OBSERVED, 0] = torch.tensor(observed)
    return state


def test_confident_observed_needs_both_an_observation_and_a_confident_value() -> None:
    state = _state([0.9, 0.9, 0.1, 0.5, 0.6], [1, 0, 1, 1, 1])
    assert confident_observed(state)[0].tolist() == [True, False, True, False, False]


def test_model_input_maps_to_minus_one_one_and_keeps_the_mask() -> None:
    state = _state([0.0, 0.5, 1.0], [0, 1, 1])
    state[Channel.INTENSITY, 0] = torch.tensor([0.0, 0.25, 1.0])
    x = model_input(state[None])
    assert x.shape == (1, 3, 1, 3)
    assert x[0, 0, 0].tolist() == [-1.0, 0.0, 1.0]
    assert x[0, 1, 0].tolist() == [-1.0, -0.5, 1.0]
    assert x[0, 2, 0].tolist() == [0.0, 1.0, 1.0]


def test_future_half_state_unsees_every_cell_the_past_saw() -> None:
    grid = GridSpec(64)
    rng = np.random.default_rng(0)
    past = torch.from_numpy(np.stack([empty_state(grid)] * 2))
    full = past.clone()
    seen_past = torch.from_numpy(rng.random((2, 64, 64)) < 0.3)
    seen_full = seen_past | torch.from_numpy(rng.random((2, 64, 64)) < 0.3)
    past[:, Channel.OBSERVED] = seen_past.float()
    full[:, Channel.OBSERVED] = seen_full.float()
    full[:, Channel.ROAD] = torch.where(seen_full, 0.9, 0.5)
    full[:, Channel.INTENSITY] = torch.where(seen_full, 0.3, 0.0)
    half = future_half_state(past, full)
    assert torch.all(half[:, Channel.OBSERVED][seen_past] == 0)
    assert torch.all(half[:, Channel.ROAD][seen_past] == 0.5)
    only_future = seen_full & ~seen_past
    assert torch.equal(half.permute(1, 0, 2, 3)[:, only_future], full.permute(1, 0, 2, 3)[:, only_future])


def test_states_with_nan_wrong_shape_or_out_of_range_are_refused() -> None:
    good = torch.from_numpy(np.stack([empty_state(GridSpec(64))]))
    check_states(good, 64, "x")
    with pytest.raises(InvalidStateError, match="expected"):
        check_states(good, 128, "x")
    bad = good.clone()
    bad[0, 0, 0, 0] = float("nan")
    with pytest.raises(InvalidStateError, match="non-finite"):
        check_states(bad, 64, "x")
    bad = good.clone()
    bad[0, 1, 3, 3] = 1.5
    with pytest.raises(InvalidStateError, match="outside"):
        check_states(bad, 64, "x")
