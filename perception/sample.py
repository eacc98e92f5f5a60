"""The unit of training data: one partial world state (past), its future-completed twin (full) and metadata."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from perception.grid import Channel


@dataclass(frozen=True)
class SampleMeta:
    """Where a sample came from. ``pose`` is the present ego pose in the log's odometry frame (x, y, yaw)."""

    log_name: str
    frame_index: int
    timestamp_ns: int
    pose_xy_yaw: tuple[float, float, float]
    labels_source: str  # "labels" (the log's semantic ids), "learned" (road labeller) or "geometric" (fallback)
    odometry: str  # "kiss-icp" or "log"
    labeller_version: str | None = None  # the learned labeller's version when labels_source == "learned"


@dataclass
class BevSample:
    """One training sample. Arrays are (N_CHANNELS, H, W) float32 in probability space (see ``grid.Channel``).

    ``trajectory`` is the ego path (T, 3: x, y, yaw) in the present ego frame, past and future.
    ``x_star`` is pseudo ground truth, filled later by stage 1 (None until then).
    """

    x_past: NDArray[np.float32]
    x_full: NDArray[np.float32]
    trajectory: NDArray[np.float32]
    meta: SampleMeta
    x_star: NDArray[np.float32] | None = None
    extras: dict[str, float] = field(default_factory=dict)

    def observed_fraction(self, which: str = "past") -> float:
        state = self.x_past if which == "past" else self.x_full
        return float(np.mean(state[Channel.OBSERVED] > 0.5))
