"""``LearnedRoadLabeller``: a trained RoadNet behind ``perception.road_features.RoadLabeller``, for ingestion."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray

from perception.ground import GroundRules
from perception.road_features import FeatureSpec, point_classes, sweep_cells
from worldmodel.errors import CheckpointError
from worldmodel.road_labeller.checkpoint import LabellerCheckpoint, load_labeller_checkpoint
from worldmodel.road_labeller.network import RoadNet

LEARNED = "learned"


class LearnedRoadLabeller:
    """Per-cell road probability from RoadNet, thresholded; road points are the ground band of road cells."""

    source = LEARNED

    def __init__(
        self,
        net: RoadNet,
        spec: FeatureSpec,
        threshold: float = 0.5,
        version: str | None = None,
        rules: GroundRules = GroundRules(),
    ) -> None:
        self.net = net.eval()
        self.spec = spec
        self.threshold = threshold
        self.version = version
        self.rules = rules

    @classmethod
    def from_checkpoint(cls, ckpt: LabellerCheckpoint, rules: GroundRules = GroundRules()) -> LearnedRoadLabeller:
        net = RoadNet(ckpt.net)
        try:
            net.load_state_dict(ckpt.weights)
        except RuntimeError as exc:
            raise CheckpointError(f"road-labeller weights do not fit its config: {exc}") from None
        return cls(net, ckpt.spec, ckpt.threshold, ckpt.state.get("version"), rules)

    @classmethod
    def load(cls, folder: str | Path, rules: GroundRules = GroundRules()) -> LearnedRoadLabeller:
        return cls.from_checkpoint(load_labeller_checkpoint(Path(folder)), rules)

    def road_probability(self, features: NDArray[np.float32]) -> NDArray[np.float32]:
        """(C, S, S) or (B, C, S, S) features -> road probability of the same spatial shape."""
        batch = features[None] if features.ndim == 3 else features
        with torch.inference_mode():
            logits = self.net(torch.from_numpy(np.ascontiguousarray(batch, dtype=np.float32)))
        prob = torch.sigmoid(logits).numpy()
        return prob[0] if features.ndim == 3 else prob

    def classify(
        self, points: NDArray[np.float64], intensity: NDArray[np.float32] | None, path_xy: NDArray[np.float64]
    ) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
        reads_vote = "geometric_road" in self.net.config.inputs
        cells = sweep_cells(points, intensity, path_xy, self.spec, self.rules, geometric=reads_vote)
        road = self.road_probability(cells.features) > self.threshold
        return point_classes(cells, road & (cells.features[0] > 0), len(points))
