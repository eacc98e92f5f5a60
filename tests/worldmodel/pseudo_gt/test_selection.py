"""Texture snapshot selection: the distance it ranks by, and which snapshot training keeps."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from perception.grid import Channel
from worldmodel.pseudo_gt import PseudoGroundTruth, Stage1Batch, train_stage1
from worldmodel.pseudo_gt.selection import SnapshotSelector, inpainted_intensity, wasserstein_1d

from .test_checkpoint import TINY
from .toy_worlds import ToySource, toy_pairs


def test_wasserstein_is_zero_for_equal_samples_and_the_shift_between_shifted_ones() -> None:
    rng = np.random.default_rng(0)
    a = rng.uniform(0.1, 0.5, 5000)
    assert wasserstein_1d(a, a.copy()) == 0.0
    assert wasserstein_1d(a + 0.2, a) == pytest.approx(0.2, abs=1e-9)
    assert wasserstein_1d(rng.permutation(a), a) == 0.0  # order does not matter, only the distribution
    assert wasserstein_1d(np.array([]), a) == float("inf")


def test_the_selector_keeps_the_snapshot_nearest_to_observed_road() -> None:
    _, x_full, _ = toy_pairs(4, 16, seed=2)
    selector = SnapshotSelector(x_full)
    target = float(np.median(selector.reference))
    layer = torch.nn.Linear(1, 1)
    distances = []
    for step, level in ((10, 0.9), (20, target), (30, 0.0)):
        x_star = x_full.copy()
        unseen = x_full[:, Channel.OBSERVED] <= 0.5
        x_star[:, Channel.ROAD][unseen] = 1.0
        x_star[:, Channel.INTENSITY][unseen] = level
        assert inpainted_intensity(x_full, x_star).size == int(unseen.sum()) > 0
        with torch.no_grad():
            layer.weight.fill_(step)
        distances.append(selector.consider(step, x_star, layer))
    assert selector.best is not None and selector.best.step == 20 and distances[1] == min(distances)
    with torch.no_grad():
        layer.weight.fill_(0.0)
    selector.restore_best(layer)
    assert float(layer.weight.detach()) == 20.0  # the kept weights are a copy, not the live tensor


class FixedSource:
    """Always the same pairs: the states a holdout scores on are then known exactly."""

    def __init__(self, x_past: np.ndarray, x_full: np.ndarray) -> None:
        self.x_past, self.x_full = x_past, x_full

    def next_batch(self, batch_size: int) -> Stage1Batch:
        return Stage1Batch(self.x_past[:batch_size], self.x_full[:batch_size])


def test_training_serves_the_best_scored_texture_snapshot(tmp_path: Path) -> None:
    config = replace(TINY, train=replace(TINY.train, texture_steps=6, texture_select_every=2, texture_ema=0.5))
    x_past, x_full, _ = toy_pairs(8, 16, seed=0)
    h_past, h_full, _ = toy_pairs(4, 16, seed=7)
    result = train_stage1(ToySource(x_past, x_full), config, tmp_path, holdout=FixedSource(h_past, h_full))
    state = json.loads((result.path / "state.json").read_text())
    scored = state["texture_snapshot_scores"]
    assert [step for step, _ in scored] == [2, 4, 6]
    assert len({d for _, d in scored}) == 3  # the snapshots differ
    best_step, best_distance = min(scored, key=lambda sd: sd[1])
    assert state["texture_snapshot"] == {"step": best_step, "distance": pytest.approx(best_distance)}
    # The served generator is that snapshot: rescoring the loaded model on the same states gives its distance.
    states = np.concatenate([h_full[: config.train.texture_batch]] * 16)
    served = PseudoGroundTruth.load(result.path).fill(states)
    assert SnapshotSelector(states).consider(0, served, torch.nn.Linear(1, 1)) == pytest.approx(best_distance, rel=1e-6)
