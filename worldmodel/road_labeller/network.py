"""RoadNet: per-cell road logits from the sweep feature grid.

A small U-Net: a 3x3 stem, three stride-2 levels (down to a 20x20 grid at the default 160 cells) and back up
with skips. Road is told from a sidewalk or a verge by its context (curbs, width, where the car drives) more than
by one cell, and the coarse levels see about 40 m at a time for a fraction of the cost of dilated convolutions
at full resolution, at an equal or better held-out road IoU (comparison in ``docs/measurements.md``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from perception.road_features import FEATURES

# The feature channels RoadNet reads by default. Where a cell lies (forward, lateral) and how far it is from the
# path driven so far are left out: they let the net learn the road widths and layouts of the worlds it trained on,
# which do not carry over to a world style it never saw. The geometric classifier's vote is left out too: where no
# curb bounds the road it calls the flat verge road, and a net trained where curbs do trusts it there
# (leave-one-style-out figures in docs/road-labeller.md).
UNUSED_FEATURES = ("forward", "lateral", "path_distance", "geometric_road")
DEFAULT_INPUTS: tuple[str, ...] = tuple(f for f in FEATURES if f not in UNUSED_FEATURES)


@dataclass(frozen=True)
class RoadNetConfig:
    inputs: tuple[str, ...] = DEFAULT_INPUTS  # names from FEATURES, in this order into the stem
    widths: tuple[int, ...] = (16, 24, 32, 32)  # channels at full resolution, then at each halving

    def __post_init__(self) -> None:
        unknown = sorted(set(self.inputs) - set(FEATURES))
        if unknown:
            raise ValueError(f"RoadNet inputs {unknown} are not feature channels; known: {', '.join(FEATURES)}")
        if not self.inputs or len(self.widths) < 2 or min(self.widths) < 1:
            raise ValueError("RoadNet needs input channels and at least two positive widths")

    @property
    def channels(self) -> list[int]:
        """Indices of ``inputs`` in the full feature grid."""
        return [FEATURES.index(name) for name in self.inputs]

    def to_json(self) -> dict[str, object]:
        return {**asdict(self), "inputs": list(self.inputs), "widths": list(self.widths)}

    @classmethod
    def from_json(cls, data: dict[str, object]) -> RoadNetConfig:
        widths = data.get("widths")
        inputs = data.get("inputs")
        legacy = data.get("in_channels")
        if inputs is None and isinstance(legacy, int):
            # Checkpoints written before ``inputs`` existed read the first ``in_channels`` features.
            inputs = list(FEATURES[:legacy])
        if not isinstance(widths, list) or not isinstance(inputs, list):
            raise ValueError("RoadNet config needs inputs (list of feature names) and widths (list)")
        return cls(tuple(str(name) for name in inputs), tuple(int(w) for w in widths))


class RoadNet(nn.Module):
    channels: Tensor  # the ``inputs`` channel indices (a buffer, so it follows the net's device)

    def __init__(self, config: RoadNetConfig = RoadNetConfig()) -> None:
        super().__init__()
        self.config = config
        w = config.widths
        self.register_buffer("channels", torch.tensor(config.channels, dtype=torch.long), persistent=False)
        self.stem = nn.Conv2d(len(config.inputs), w[0], 3, padding=1)
        self.down = nn.ModuleList(nn.Conv2d(w[i], w[i + 1], 3, stride=2, padding=1) for i in range(len(w) - 1))
        self.mid = nn.ModuleList(nn.Conv2d(w[i + 1], w[i + 1], 3, padding=1) for i in range(len(w) - 1))
        self.up = nn.ModuleList(nn.Conv2d(w[i + 1] + w[i], w[i], 3, padding=1) for i in range(len(w) - 1))
        self.head = nn.Conv2d(w[0], 1, 1)

    def forward(self, features: Tensor) -> Tensor:
        """(B, len(FEATURES), H, W) features -> (B, H, W) road logits (the net reads its ``inputs`` channels)."""
        levels = [F.relu(self.stem(features.index_select(1, self.channels)))]
        for down, mid in zip(self.down, self.mid, strict=True):
            levels.append(F.relu(mid(F.relu(down(levels[-1])))))
        h = levels[-1]
        for i in reversed(range(len(self.up))):
            skip = levels[i]
            h = F.interpolate(h, size=skip.shape[-2:], mode="nearest")
            h = F.relu(self.up[i](torch.cat([h, skip], dim=1)))
        return self.head(h)[:, 0]
