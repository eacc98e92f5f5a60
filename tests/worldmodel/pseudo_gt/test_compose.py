"""Composition of x_star: confident observations are kept, structure is thresholded, texture fills holes only."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pytest
import torch

from perception.grid import N_CHANNELS, Channel
from worldmodel.errors import InvalidStateError
from worldmodel.pseudo_gt.compose import completed_structure, compose_x_star


def _random_full(rng: np.random.Generator, b: int = 3, size: int = 32) -> np.ndarray:
    x = rng.random((b, N_CHANNELS, size, size)).astype(np.float32)
    observed = rng.random((b, size, size)) < 0.5
    x[:, Channel.OBSERVED] = observed
    x[:, Channel.ROAD] = np.where(
        observed, rng.choice([0.05, 0.2, 0.25, 0.5, 0.6, 0.75, 0.8, 0.95], observed.shape), 0.5
    )
    x[:, Channel.INTENSITY] = np.where(observed, x[:, Channel.INTENSITY], 0.0)
    return x


class _Composed(NamedTuple):
    x_full: np.ndarray
    structure: np.ndarray
    texture: np.ndarray
    x_star: np.ndarray
    observed: np.ndarray
    confident: np.ndarray  # observed with a road value of at most 0.25 or above 0.75


def _composed(seed: int) -> _Composed:
    """x_star composed of a random x_full, structure and texture, with the cells the rules tell apart."""
    rng = np.random.default_rng(seed)
    x_full = _random_full(rng)
    structure = rng.random(x_full[:, 0].shape).astype(np.float32)
    texture = rng.random(x_full[:, 0].shape).astype(np.float32)
    x_star = compose_x_star(x_full, structure, texture)
    road, observed = x_full[:, Channel.ROAD], x_full[:, Channel.OBSERVED] > 0.5
    confident = observed & ((road > 0.75) | (road < 0.25))
    return _Composed(x_full, structure, texture, x_star, observed, confident)


def test_every_confidently_observed_cell_keeps_its_observation() -> None:
    c = _composed(seed=0)
    assert c.confident.sum() > 100
    for channel in Channel:
        if channel != Channel.OBSERVED:
            assert np.array_equal(c.x_star[:, channel][c.confident], c.x_full[:, channel][c.confident]), channel.name
    assert np.all(c.x_star[:, Channel.OBSERVED] == 1.0)


def test_other_cells_take_the_thresholded_structure_and_texture_only_on_never_observed_road() -> None:
    x_full, structure, texture, x_star, observed, confident = _composed(seed=1)
    rest = ~confident
    assert np.array_equal(x_star[:, Channel.ROAD][rest], (structure[rest] > 0.5).astype(np.float32))
    new_road = ~observed & (structure > 0.5)
    assert np.array_equal(x_star[:, Channel.INTENSITY][new_road], texture[new_road])
    assert np.all(x_star[:, Channel.INTENSITY][~observed & (structure <= 0.5)] == 0)
    ambiguous_road = observed & ~confident & (structure > 0.5)  # observed: the observation, not the texture
    assert np.array_equal(x_star[:, Channel.INTENSITY][ambiguous_road], x_full[:, Channel.INTENSITY][ambiguous_road])
    single = compose_x_star(x_full[0], structure[0], texture[0])
    assert np.array_equal(single, x_star[0])


def test_texture_masks_follow_the_same_rules() -> None:
    rng = np.random.default_rng(2)
    x_full = _random_full(rng)
    structure = rng.random(x_full[:, 0].shape).astype(np.float32)
    t = completed_structure(torch.from_numpy(x_full), torch.from_numpy(structure))
    x_star = compose_x_star(x_full, structure, np.zeros_like(structure))
    observed = x_full[:, Channel.OBSERVED] > 0.5
    road_star = (x_star[:, Channel.ROAD] > 0.5).astype(np.float32)
    assert np.array_equal(t.road.numpy(), road_star)
    assert np.array_equal(t.m_real.numpy(), road_star * observed)
    assert np.array_equal(t.m_fake.numpy(), road_star * ~observed)
    assert np.all((t.m_real * t.m_fake).numpy() == 0)


def test_mismatched_shapes_are_refused() -> None:
    x_full = np.zeros((6, 32, 32), np.float32)
    with pytest.raises(InvalidStateError):
        compose_x_star(x_full, np.zeros((16, 16), np.float32), np.zeros((32, 32), np.float32))
    with pytest.raises(InvalidStateError):
        compose_x_star(
            np.zeros((3, 32, 32), np.float32), np.zeros((32, 32), np.float32), np.zeros((32, 32), np.float32)
        )
