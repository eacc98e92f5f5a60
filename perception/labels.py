"""Per-point semantic ids to the classes the BEV counts: road, other (static, not road), dynamic (vehicles, also
not road) or dropped (people and riders say nothing about the static road). Defaults are SemanticKITTI ids.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
from numpy.typing import NDArray

# SemanticKITTI (https://www.semantic-kitti.org/dataset.html).
DEFAULT_ROAD_LABELS = (40, 44, 60)  # road, parking, lane marking
DEFAULT_DYNAMIC_LABELS = (10, 13, 18, 20, 252, 253, 254, 255, 256, 257, 258, 259)
DEFAULT_DROPPED_LABELS = (0, 1, 11, 15, 30, 31, 32)  # unlabelled, outlier, bicycle, motorcycle, person, riders
# Ground that is not road (sidewalk, other ground, terrain): feeds the elevation channel only.
DEFAULT_GROUND_LABELS = (48, 49, 72)

_LUT_SIZE = 1 << 16  # labels are masked to their lower 16 bits (instance ids live above)


class PointClass(IntEnum):
    DROPPED = 0
    ROAD = 1
    OTHER = 2
    DYNAMIC = 3


@dataclass(frozen=True)
class LabelMap:
    """Which semantic ids are road, dynamic, dropped or (non-road) ground; every other id is static not-road."""

    road: tuple[int, ...] = DEFAULT_ROAD_LABELS
    dynamic: tuple[int, ...] = DEFAULT_DYNAMIC_LABELS
    dropped: tuple[int, ...] = DEFAULT_DROPPED_LABELS
    ground: tuple[int, ...] = DEFAULT_GROUND_LABELS
    _classes: NDArray[np.uint8] = field(init=False, repr=False, compare=False)
    _ground: NDArray[np.bool_] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        groups = {"road": self.road, "dynamic": self.dynamic, "dropped": self.dropped}
        seen: dict[int, str] = {}
        for name, ids in groups.items():
            for label in ids:
                if not 0 <= label < _LUT_SIZE:
                    raise ValueError(f"{name} label {label} outside 0..{_LUT_SIZE - 1}")
                if label in seen:
                    raise ValueError(f"label {label} is both {seen[label]} and {name}")
                seen[label] = name
        classes = np.full(_LUT_SIZE, PointClass.OTHER, dtype=np.uint8)
        classes[list(self.road)] = PointClass.ROAD
        classes[list(self.dynamic)] = PointClass.DYNAMIC
        classes[list(self.dropped)] = PointClass.DROPPED
        ground = np.zeros(_LUT_SIZE, dtype=bool)
        ground[list(self.road)] = True
        ground[[g for g in self.ground if 0 <= g < _LUT_SIZE]] = True
        object.__setattr__(self, "_classes", classes)
        object.__setattr__(self, "_ground", ground)

    @classmethod
    def from_lists(
        cls,
        road: Sequence[int],
        dynamic: Sequence[int],
        dropped: Sequence[int],
        ground: Sequence[int] = DEFAULT_GROUND_LABELS,
    ) -> LabelMap:
        return cls(tuple(road), tuple(dynamic), tuple(dropped), tuple(ground))

    def classify(self, labels: NDArray[np.integer]) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
        """(class per point as ``PointClass`` values, ground flag per point)."""
        index = np.asarray(labels, dtype=np.int64) & (_LUT_SIZE - 1)
        return self._classes[index], self._ground[index]
