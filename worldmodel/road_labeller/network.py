"""RoadNet: per-cell road logits from the sweep feature grid.

A small U-Net: a 3x3 stem, three stride-2 levels (down to a 20x20 grid at the default 160 cells) and back up
with skips. Road is told from a sidewalk or a verge by its context (curbs, width, where the car drives) more than
by one cell, and the coarse levels see about 40 m at a time for a fraction of the cost of dilated convolutions
at full resolution (measured on this CPU, one thread: 30 ms a sweep against 65 ms for a six-layer dilated stack of
16 channels, with held-out road IoU 77.3 against 76.3 at equal steps).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from perception.road_features import FEATURES


@dataclass(frozen=True)
class RoadNetConfig:
    in_channels: int = len(FEATURES)
    widths: tuple[int, ...] = (16, 24, 32, 32)  # channels at full resolution, then at each halving

    def __post_init__(self) -> None:
        if self.in_channels < 1 or len(self.widths) < 2 or min(self.widths) < 1:
            raise ValueError("RoadNet needs input channels and at least two positive widths")

    def to_json(self) -> dict[str, object]:
        return {**asdict(self), "widths": list(self.widths)}

    @classmethod
    def from_json(cls, data: dict[str, object]) -> RoadNetConfig:
        widths = data.get("widths")
        channels = data.get("in_channels")
        if not isinstance(widths, list) or not isinstance(channels, int):
            raise ValueError("RoadNet config needs in_channels (int) and widths (list)")
        return cls(channels, tuple(int(w) for w in widths))


class RoadNet(nn.Module):
    def __init__(self, config: RoadNetConfig = RoadNetConfig()) -> None:
        super().__init__()
        self.config = config
        w = config.widths
        self.stem = nn.Conv2d(config.in_channels, w[0], 3, padding=1)
        self.down = nn.ModuleList(nn.Conv2d(w[i], w[i + 1], 3, stride=2, padding=1) for i in range(len(w) - 1))
        self.mid = nn.ModuleList(nn.Conv2d(w[i + 1], w[i + 1], 3, padding=1) for i in range(len(w) - 1))
        self.up = nn.ModuleList(nn.Conv2d(w[i + 1] + w[i], w[i], 3, padding=1) for i in range(len(w) - 1))
        self.head = nn.Conv2d(w[0], 1, 1)

    def forward(self, features: Tensor) -> Tensor:
        """(B, C, H, W) features -> (B, H, W) road logits."""
        levels = [F.relu(self.stem(features))]
        for down, mid in zip(self.down, self.mid, strict=True):
            levels.append(F.relu(mid(F.relu(down(levels[-1])))))
        h = levels[-1]
        for i in reversed(range(len(self.up))):
            skip = levels[i]
            h = F.interpolate(h, size=skip.shape[-2:], mode="nearest")
            h = F.relu(self.up[i](torch.cat([h, skip], dim=1)))
        return self.head(h)[:, 0]
