"""Train and score RoadNet on labelled sweeps.

``collect_cells`` turns labelled logs into per-sweep feature grids with per-cell road targets (every ``every``-th
sweep: neighbouring sweeps see nearly the same cells). ``train_road_net`` fits RoadNet with masked binary
cross-entropy on random crops; ``score_cells`` gives precision / recall / IoU (percent) of road cells against the
labels, the figures the labeller's promotion gate and benchmark compare.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from pydantic import BaseModel

from perception.labels import LabelMap
from perception.odometry import OdometryName
from perception.road_features import FEATURES, FeatureSpec, road_targets, sweep_cells
from perception.sweeps import localised_sweeps
from worldmodel.errors import UnlabelledLogError
from worldmodel.road_labeller.network import RoadNet, RoadNetConfig

GEOMETRIC_CHANNEL = FEATURES.index("geometric_road")
OCCUPIED_CHANNEL = FEATURES.index("occupied")


@dataclass
class LabelledCells:
    """``features`` (K, C, S, S) float16, ``target`` (K, S, S) uint8 road, ``mask`` (K, S, S) labelled cells."""

    features: NDArray[np.float16]
    target: NDArray[np.uint8]
    mask: NDArray[np.bool_]

    def __len__(self) -> int:
        return len(self.features)

    @classmethod
    def concat(cls, parts: Sequence[LabelledCells]) -> LabelledCells:
        return cls(*(np.concatenate([getattr(p, k) for p in parts]) for k in ("features", "target", "mask")))


def collect_cells(
    log: str | Path,
    label_map: LabelMap = LabelMap(),
    spec: FeatureSpec = FeatureSpec(),
    every: int = 3,
    odometry: OdometryName = "log",
) -> LabelledCells:
    """Feature grids and road targets of every ``every``-th sweep of one labelled log."""
    feats: list[NDArray[np.float16]] = []
    targets: list[NDArray[np.uint8]] = []
    masks: list[NDArray[np.bool_]] = []
    for sweep in localised_sweeps(log, odometry, every=every, path_m=spec.range_m):
        if sweep.labels is None:
            raise UnlabelledLogError(f"{Path(log).name} has no per-point labels to learn road from")
        classes, _ = label_map.classify(sweep.labels)
        cells = sweep_cells(sweep.points, sweep.intensity, sweep.path_xy, spec)
        target, mask = road_targets(cells, classes)
        feats.append(cells.features.astype(np.float16))
        targets.append(target.astype(np.uint8))
        masks.append(mask & (cells.features[OCCUPIED_CHANNEL] > 0))
    side = spec.side
    if not feats:
        return LabelledCells(
            np.zeros((0, len(FEATURES), side, side), np.float16),
            np.zeros((0, side, side), np.uint8),
            np.zeros((0, side, side), bool),
        )
    return LabelledCells(np.stack(feats), np.stack(targets), np.stack(masks))


class LabellerTrainConfig(BaseModel):
    steps: int = 400
    batch: int = 8
    lr: float = 3e-3
    crop: int = 96  # cells; the full grid is 160 at the default spec
    seed: int = 0


class CellScores(BaseModel):
    """Road cells against the labels, in percent, over ``cells`` labelled cells."""

    precision: float
    recall: float
    iou: float
    road_share: float  # share of labelled cells predicted road
    true_road_share: float
    cells: int


def score_cells(pred: NDArray[np.bool_], target: NDArray[np.uint8], mask: NDArray[np.bool_]) -> CellScores:
    p, t = pred[mask], target[mask].astype(bool)
    tp = float(np.count_nonzero(p & t))
    fp = float(np.count_nonzero(p & ~t))
    fn = float(np.count_nonzero(~p & t))
    n = max(int(mask.sum()), 1)
    return CellScores(
        precision=100.0 * tp / max(tp + fp, 1.0),
        recall=100.0 * tp / max(tp + fn, 1.0),
        iou=100.0 * tp / max(tp + fp + fn, 1.0),
        road_share=100.0 * float(p.sum()) / n,
        true_road_share=100.0 * float(t.sum()) / n,
        cells=int(mask.sum()),
    )


def geometric_scores(data: LabelledCells) -> CellScores:
    """The geometric classifier's cells (a feature channel) scored the same way: the baseline to beat."""
    return score_cells(data.features[:, GEOMETRIC_CHANNEL] > 0.5, data.target, data.mask)


def predict(net: RoadNet, data: LabelledCells, threshold: float = 0.5, batch: int = 8) -> NDArray[np.bool_]:
    net.eval()
    out = np.zeros(data.target.shape, dtype=bool)
    with torch.inference_mode():
        for i in range(0, len(data), batch):
            x = torch.from_numpy(data.features[i : i + batch].astype(np.float32))
            out[i : i + batch] = torch.sigmoid(net(x)).numpy() > threshold
    return out & (data.features[:, OCCUPIED_CHANNEL] > 0)


def training_batch(
    data: LabelledCells, batch: int, crop: int, rng: np.random.Generator
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    """(features, targets, mask) of ``batch`` random sweeps, one random ``crop``-cell window for the batch."""
    side = data.features.shape[-1]
    crop = min(crop, side)
    idx = rng.integers(0, len(data), batch)
    r0, c0 = rng.integers(0, side - crop + 1, 2)
    rows, cols = slice(r0, r0 + crop), slice(c0, c0 + crop)
    return (
        data.features[idx][..., rows, cols].astype(np.float32),
        data.target[idx][..., rows, cols].astype(np.float32),
        data.mask[idx][..., rows, cols].astype(np.float32),
    )


def train_road_net(
    data: LabelledCells,
    config: LabellerTrainConfig = LabellerTrainConfig(),
    net_config: RoadNetConfig = RoadNetConfig(),
    init: dict[str, torch.Tensor] | None = None,
    on_progress: Callable[[int, float], None] | None = None,
) -> RoadNet:
    """Fit RoadNet on random crops of ``data`` (masked BCE; one-cycle learning rate)."""
    if len(data) == 0:
        raise ValueError("no labelled sweeps to train the road labeller on")
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    net = RoadNet(net_config)
    if init is not None:
        net.load_state_dict(init)
    net.train()
    optimiser = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=config.lr, total_steps=config.steps)
    for step in range(config.steps):
        xs, ys, ms = training_batch(data, config.batch, config.crop, rng)
        x, y, m = (torch.from_numpy(a) for a in (xs, ys, ms))
        loss_map = F.binary_cross_entropy_with_logits(net(x), y, reduction="none")
        loss = (loss_map * m).sum() / m.sum().clamp(min=1.0)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        schedule.step()
        if on_progress is not None:
            on_progress(step + 1, loss.item())
    return net.eval()
