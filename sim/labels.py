"""SemanticKITTI class ids used by the simulator, and the lidar reflectivity of each material.

The ids are the SemanticKITTI ones (https://www.semantic-kitti.org/dataset.html) so that the perception label
mapping written for real labelled data applies unchanged to simulated logs.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum


class Label(IntEnum):
    """SemanticKITTI ids the simulator emits."""

    CAR = 10
    ROAD = 40
    PARKING = 44
    SIDEWALK = 48
    BUILDING = 50
    FENCE = 51
    LANE_MARKING = 60
    VEGETATION = 70
    TRUNK = 71
    TERRAIN = 72
    POLE = 80
    TRAFFIC_SIGN = 81
    MOVING_CAR = 252


# Surfaces a car may drive on: what the true road raster marks as road (matches the perception defaults).
ROAD_LABELS: tuple[int, ...] = (Label.ROAD, Label.PARKING, Label.LANE_MARKING)
# Ground surfaces the heightfield carries (everything else is a 3-D primitive).
GROUND_LABELS: tuple[int, ...] = (Label.ROAD, Label.PARKING, Label.SIDEWALK, Label.LANE_MARKING, Label.TERRAIN)


@dataclass(frozen=True)
class Reflectivity:
    """Mean and spread of the lidar intensity (0..1, KITTI-like scale) returned by one material."""

    mean: float
    spread: float  # per-object (or per-patch) variation of the mean; per-point noise is added by the lidar


# Calibrated loosely on the real HDL-64 scans in ../shared/data: ground median about 0.27, overall median
# about 0.3, bright painted lines and signs well above 0.6.
REFLECTIVITY: dict[int, Reflectivity] = {
    Label.ROAD: Reflectivity(0.22, 0.04),
    Label.PARKING: Reflectivity(0.26, 0.04),
    Label.LANE_MARKING: Reflectivity(0.72, 0.08),
    Label.SIDEWALK: Reflectivity(0.36, 0.05),
    Label.TERRAIN: Reflectivity(0.30, 0.06),
    Label.BUILDING: Reflectivity(0.30, 0.10),
    Label.FENCE: Reflectivity(0.28, 0.06),
    Label.VEGETATION: Reflectivity(0.38, 0.06),
    Label.TRUNK: Reflectivity(0.30, 0.05),
    Label.POLE: Reflectivity(0.35, 0.08),
    Label.TRAFFIC_SIGN: Reflectivity(0.90, 0.05),
    Label.CAR: Reflectivity(0.30, 0.15),
    Label.MOVING_CAR: Reflectivity(0.30, 0.15),
}
