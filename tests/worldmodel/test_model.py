"""Sampling from a loaded world model: shapes, seeding, chunking, merged requests, keep_observed, bad input."""

from __future__ import annotations

import gc
import weakref
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.worldmodel.roads import road_dataset
from worldmodel.errors import CheckpointError, InvalidRequestError, InvalidStateError
from worldmodel.hvae import HierarchicalVAE
from worldmodel.model import CPU_GROUP_BYTES, WorldModel
from worldmodel.presets import PRESETS


@pytest.fixture(scope="module")
def model() -> WorldModel:
    torch.manual_seed(0)
    return WorldModel(HierarchicalVAE(PRESETS["tiny"]), "tiny-test", torch.device("cpu"))


@pytest.fixture(scope="module")
def state() -> np.ndarray:
    past, _, _ = road_dataset(1, seed=2)
    return past[0]


def test_samples_are_complete_worlds_in_probability_space(model: WorldModel, state: np.ndarray) -> None:
    worlds = model.sample(state, n=3, seed=1)
    assert worlds.shape == (3, 2, 64, 64) and worlds.dtype == np.float32
    assert worlds.min() >= 0.0 and worlds.max() <= 1.0
    # Storage convention: no intensity off road.
    assert np.all(worlds[:, 1][worlds[:, 0] < 0.5] == 0.0)
    assert model.preset == "tiny" and model.grid_size == 64 and model.max_samples == PRESETS["tiny"].max_samples


def test_fixed_seed_reproduces_and_samples_differ(model: WorldModel, state: np.ndarray) -> None:
    a = model.sample(state, n=4, seed=7)
    np.testing.assert_array_equal(a, model.sample(state, n=4, seed=7))
    assert not np.array_equal(a, model.sample(state, n=4, seed=8))
    assert not np.allclose(a[0], a[1])  # different noise per sample


def test_sample_j_does_not_depend_on_chunking_or_n(model: WorldModel, state: np.ndarray) -> None:
    many = model.sample(state, n=12, seed=3)  # 12 > sample_chunk 8: two chunks
    few = model.sample(state, n=2, seed=3)
    np.testing.assert_allclose(many[:2], few, atol=1e-5)


def test_sample_groups_change_nothing_but_speed(model: WorldModel, state: np.ndarray) -> None:
    # The CPU default decodes tiny's 64² blocks for all 8 samples of a chunk together; 1 byte splits every
    # sample off at the first block, None keeps one group.
    assert model.group_bytes == CPU_GROUP_BYTES
    other = road_dataset(1, seed=5)[0][0]
    grouped = model.sample_many([state, other], [3, 6], seeds=[11, 12])
    for budget in (1, None):
        alone = WorldModel(model.network, model.version, model.device, group_bytes=budget)
        assert alone.group_bytes == budget
        for got, want in zip(alone.sample_many([state, other], [3, 6], seeds=[11, 12]), grouped, strict=True):
            np.testing.assert_allclose(got, want, atol=1e-5)


@pytest.mark.parametrize("group_bytes", [None, 1])
def test_sampling_leaves_no_reference_cycle_that_keeps_the_model(state: np.ndarray, group_bytes: int | None) -> None:
    # Issue 31's soak: the decoder's recursive closure held itself in its own cell, so every pass left a cycle that
    # kept its activations and the network alive until a full collection (minutes on the API: a model per swap).
    # With the collector off, the network must die with its last reference. 1 byte exercises the group split.
    torch.manual_seed(0)
    model = WorldModel(HierarchicalVAE(PRESETS["tiny"]), "tiny", torch.device("cpu"), group_bytes=group_bytes)
    gc.collect()
    gc.disable()
    try:
        model.sample(state, n=3, seed=1)
        decoder = weakref.ref(model.network.decoder)  # most of the weights; the cycle held it, not its parent
        del model
        assert decoder() is None, "a sampling pass left a cycle holding the decoder"
        assert gc.collect() == 0, "a sampling pass left cyclic garbage"
    finally:
        gc.enable()


def test_mixture_head_samples_read_their_own_uniforms_in_every_group(state: np.ndarray) -> None:
    # The dmol head draws per cell from uniform noise: each group must get its own samples' rows of it.
    torch.manual_seed(0)
    network = HierarchicalVAE(PRESETS["tiny"].model_copy(update={"likelihood": "dmol"}))
    one_group = WorldModel(network, "tiny-dmol", torch.device("cpu"), group_bytes=None).sample(state, 5, seed=21)
    alone = WorldModel(network, "tiny-dmol", torch.device("cpu"), group_bytes=1).sample(state, 5, seed=21)
    np.testing.assert_allclose(alone, one_group, atol=1e-5)
    assert not np.allclose(one_group[0], one_group[1])  # the samples differ, so a row mix-up would show


def test_merged_requests_equal_separate_calls(model: WorldModel, state: np.ndarray) -> None:
    other = road_dataset(1, seed=5)[0][0]
    merged = model.sample_many([state, other], [3, 2], [1.0, 0.5], [11, 12])
    np.testing.assert_allclose(merged[0], model.sample(state, 3, seed=11), atol=1e-5)
    np.testing.assert_allclose(merged[1], model.sample(other, 2, temperature=0.5, seed=12), atol=1e-5)


def test_compact_three_channel_layout_gives_the_same_worlds(model: WorldModel, state: np.ndarray) -> None:
    np.testing.assert_array_equal(model.sample(state, 2, seed=4), model.sample(state[:3].copy(), 2, seed=4))


def test_keep_observed_copies_the_observed_cells(model: WorldModel, state: np.ndarray) -> None:
    worlds = model.sample(state, 2, seed=5, keep_observed=True)
    seen = state[2] > 0.5
    for w in worlds:
        np.testing.assert_array_equal(w[0][seen], state[0][seen])
        np.testing.assert_array_equal(w[1][seen], state[1][seen])
    free = model.sample(state, 2, seed=5)
    np.testing.assert_array_equal(free[:, :, ~seen], worlds[:, :, ~seen])


def test_temperature_zero_point_one_shrinks_diversity(model: WorldModel, state: np.ndarray) -> None:
    hot = model.sample(state, 6, temperature=1.0, seed=9)
    cold = model.sample(state, 6, temperature=0.1, seed=9)
    assert cold[:, 0].std(axis=0).mean() < hot[:, 0].std(axis=0).mean()


def _bad(state: np.ndarray) -> dict[str, np.ndarray]:
    nan = state.copy()
    nan[0, 3, 3] = np.nan
    high = state.copy()
    high[1, 0, 0] = 1.5
    low = state.copy()
    low[0, 0, 0] = -0.1
    return {
        "channels": state[:4],
        "grid": state[:, :32, :32],
        "ndim": state[0],
        "nan": nan,
        "above one": high,
        "below zero": low,
        "strings": np.full((6, 64, 64), "a"),
    }


@pytest.mark.parametrize("case", ["channels", "grid", "ndim", "nan", "above one", "below zero", "strings"])
def test_bad_states_are_typed_errors(model: WorldModel, state: np.ndarray, case: str) -> None:
    with pytest.raises(InvalidStateError):
        model.sample(_bad(state)[case], 1, seed=0)


def test_a_list_is_not_a_state(model: WorldModel) -> None:
    with pytest.raises(InvalidStateError, match="numpy array"):
        model.sample([[0.0]], 1)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"n": 0}, "between 1"),
        ({"n": -3}, "between 1"),
        ({"n": PRESETS["tiny"].max_samples + 1}, "between 1"),
        ({"n": 2.0}, "integer"),
        ({"n": True}, "integer"),
        ({"n": 1, "temperature": 0.0}, "temperature"),
        ({"n": 1, "temperature": float("nan")}, "temperature"),
        ({"n": 1, "temperature": 100.0}, "temperature"),
        ({"n": 1, "seed": -1}, "seed"),
        ({"n": 1, "seed": "7"}, "seed"),
    ],
)
def test_bad_requests_are_typed_errors(model: WorldModel, state: np.ndarray, kwargs: dict, message: str) -> None:
    with pytest.raises(InvalidRequestError, match=message):
        model.sample(state, **kwargs)


def test_loading_nothing_is_a_checkpoint_error(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="no checkpoint"):
        WorldModel.load(tmp_path / "missing")
    with pytest.raises(CheckpointError, match="neither"):
        WorldModel.load(tmp_path)
