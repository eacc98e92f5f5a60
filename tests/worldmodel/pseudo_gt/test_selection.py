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
from worldmodel.pseudo_gt.selection import SnapshotSelector, inpainted_intensity, statistics_distance

from .test_checkpoint import TINY
from .toy_worlds import ToySource, toy_pairs


def test_statistics_distance_is_zero_for_equal_samples_and_grows_with_each_statistic() -> None:
    rng = np.random.default_rng(0)
    road = rng.uniform(0.1, 0.5, 5000)
    assert statistics_distance(road, road.copy()) == 0.0
    assert statistics_distance(rng.permutation(road), road) == pytest.approx(0.0, abs=1e-12)  # order is irrelevant
    assert statistics_distance(road * 1.5, road) >= np.log(1.5) - 1e-9  # mean and std x1.5, and a brighter tail
    # Same mean, but twice the share above observed road's 90th percentile.
    tail = np.quantile(road, 0.9)
    brighter = np.where(rng.uniform(size=road.size) < 0.1, tail + 0.05, road)
    assert statistics_distance(brighter, road) > 0.5
    assert statistics_distance(np.array([]), road) == float("inf")
    assert statistics_distance(road, np.full(10, 0.3)) == float("inf")  # a constant reference ranks nothing


def test_the_selector_keeps_the_snapshot_nearest_to_observed_road() -> None:
    _, x_full, _ = toy_pairs(4, 16, seed=2)
    selector = SnapshotSelector(x_full)
    rng = np.random.default_rng(1)
    layer = torch.nn.Linear(1, 1)
    unseen = x_full[:, Channel.OBSERVED] <= 0.5
    distances = []
    for step, scale in ((10, 1.6), (20, 1.0), (30, 0.4)):
        x_star = x_full.copy()
        x_star[:, Channel.ROAD][unseen] = 1.0
        # Inpainted road drawn from observed road's own intensities, scaled.
        x_star[:, Channel.INTENSITY][unseen] = scale * rng.choice(selector.reference, int(unseen.sum()))
        assert inpainted_intensity(x_full, x_star).size == int(unseen.sum()) > 0
        with torch.no_grad():
            layer.weight.fill_(step)
        distances.append(selector.consider(step, x_star, layer))
    assert distances[1] < 0.3 < min(distances[0], distances[2])
    assert selector.best is not None and selector.best.step == 20
    assert selector.history == [(10, distances[0]), (20, distances[1]), (30, distances[2])]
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
    assert all(np.isfinite(d) for _, d in scored)
    best_step, best_distance = min(scored, key=lambda sd: sd[1])
    assert state["texture_snapshot"] == {"step": best_step, "distance": pytest.approx(best_distance)}
    # The served generator is that snapshot: rescoring the loaded model on the same states gives its distance.
    states = np.concatenate([h_full[: config.train.texture_batch]] * 16)
    served = PseudoGroundTruth.load(result.path).fill(states)
    assert SnapshotSelector(states).consider(0, served, torch.nn.Linear(1, 1)) == pytest.approx(best_distance, rel=1e-6)


def test_a_negative_selection_interval_is_refused() -> None:
    from worldmodel.pseudo_gt.config import TrainConfig

    with pytest.raises(ValueError, match="texture_select_every must be >= 0"):
        TrainConfig(texture_select_every=-1)
