"""RoadNet's inputs and training batches."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from perception.road_features import FEATURES
from worldmodel.road_labeller.network import DEFAULT_INPUTS, UNUSED_FEATURES, RoadNet, RoadNetConfig
from worldmodel.road_labeller.training import (
    LabelledCells,
    LabellerTrainConfig,
    predict,
    score_cells,
    train_road_net,
    training_batch,
)

SIDE = 32


def _cells(n: int = 4, seed: int = 0) -> LabelledCells:
    """Sweeps whose road is the cells with a low ground-band intensity (an easy, learnable rule)."""
    rng = np.random.default_rng(seed)
    features = rng.random((n, len(FEATURES), SIDE, SIDE)).astype(np.float32)
    features[:, FEATURES.index("occupied")] = 1.0
    road = rng.random((n, SIDE, SIDE)) < 0.3
    features[:, FEATURES.index("intensity")] = np.where(road, 0.2, 0.6)
    mask = np.ones((n, SIDE, SIDE), bool)
    mask[:, :, :4] = False
    return LabelledCells(features.astype(np.float16), road.astype(np.uint8), mask)


def test_batch_is_one_window_of_the_chosen_sweeps() -> None:
    data = _cells()
    x, y, m = training_batch(data, 6, 16, np.random.default_rng(1))
    assert x.shape == (6, len(FEATURES), 16, 16) and y.shape == m.shape == (6, 16, 16)
    # Every crop is an exact window of some sweep: features, target and mask from the same cells.
    for k in range(6):
        hits = [
            (i, r, c)
            for i in range(len(data))
            for r in range(SIDE - 15)
            for c in range(SIDE - 15)
            if np.array_equal(data.features[i, :, r : r + 16, c : c + 16].astype(np.float32), x[k])
        ]
        assert len(hits) == 1
        i, r, c = hits[0]
        assert np.array_equal(data.target[i, r : r + 16, c : c + 16], y[k])
        assert np.array_equal(data.mask[i, r : r + 16, c : c + 16], m[k].astype(bool))


def test_net_reads_only_its_inputs() -> None:
    torch.manual_seed(0)
    net = RoadNet().eval()
    assert set(DEFAULT_INPUTS) == set(FEATURES) - set(UNUSED_FEATURES)
    x = torch.rand(2, len(FEATURES), SIDE, SIDE)
    changed = x.clone()
    for name in UNUSED_FEATURES:
        changed[:, FEATURES.index(name)] = torch.rand(2, SIDE, SIDE)
    with torch.inference_mode():
        assert torch.equal(net(x), net(changed))
        changed[:, FEATURES.index("intensity")] += 0.5
        assert not torch.equal(net(x), net(changed))


def test_config_round_trip_and_older_checkpoints() -> None:
    config = RoadNetConfig(inputs=("occupied", "intensity"), widths=(8, 8))
    assert RoadNetConfig.from_json(config.to_json()) == config
    # A config written before `inputs` existed named a channel count: the first features, all of them then.
    legacy = RoadNetConfig.from_json({"in_channels": len(FEATURES), "widths": [16, 24]})
    assert legacy.inputs == FEATURES
    with pytest.raises(ValueError, match="not feature channels"):
        RoadNetConfig(inputs=("occupied", "colour"))


def test_training_learns_the_rule() -> None:
    net = train_road_net(_cells(n=8), LabellerTrainConfig(steps=150, batch=4, crop=16, lr=1e-2))
    held = _cells(n=2, seed=9)
    scores = score_cells(predict(net, held), held.target, held.mask)
    assert scores.iou > 90.0


def test_labeller_skips_the_vote_it_does_not_read_with_the_same_result() -> None:
    from perception.road_features import FeatureSpec, point_classes, sweep_cells
    from worldmodel.road_labeller.labeller import LearnedRoadLabeller

    torch.manual_seed(0)
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(-15, 15, 4000), rng.uniform(-15, 15, 4000), rng.normal(-1.7, 0.05, 4000)])
    intensity = rng.random(4000).astype(np.float32)
    spec = FeatureSpec(range_m=20.0)
    labeller = LearnedRoadLabeller(RoadNet(), spec, threshold=0.5)
    classes, ground = labeller.classify(pts, intensity, np.zeros((1, 2)))
    # The same net over the full feature grid, geometric vote computed: the same per-point answer.
    cells = sweep_cells(pts, intensity, np.zeros((1, 2)), spec)
    road = labeller.road_probability(cells.features) > 0.5
    expected = point_classes(cells, road & (cells.features[0] > 0), len(pts))
    assert np.array_equal(classes, expected[0]) and np.array_equal(ground, expected[1])
