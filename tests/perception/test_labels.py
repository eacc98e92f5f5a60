"""Label map: SemanticKITTI defaults, instance ids masked, custom maps, conflicts refused."""

from __future__ import annotations

import numpy as np
import pytest

from perception.labels import LabelMap, PointClass


def test_default_semantickitti_classes_with_instance_bits_masked() -> None:
    semantic = np.array([40, 44, 60, 10, 13, 18, 20, 252, 259, 30, 0, 50, 70, 48], dtype=np.uint32)
    labels = (np.arange(len(semantic), dtype=np.uint32) + 7 << np.uint32(16)) | semantic
    classes, ground = LabelMap().classify(labels)
    R, D, X, N = PointClass.ROAD, PointClass.DYNAMIC, PointClass.DROPPED, PointClass.OTHER
    assert classes.tolist() == [R, R, R, D, D, D, D, D, D, X, X, N, N, N]
    assert ground.tolist() == [True] * 3 + [False] * 10 + [True]  # road and sidewalk are ground


def test_custom_map_and_conflicts() -> None:
    custom = LabelMap.from_lists(road=[7], dynamic=[8], dropped=[9])
    classes, _ = custom.classify(np.array([7, 8, 9, 40]))
    assert classes.tolist() == [PointClass.ROAD, PointClass.DYNAMIC, PointClass.DROPPED, PointClass.OTHER]
    with pytest.raises(ValueError, match="both"):
        LabelMap.from_lists(road=[7], dynamic=[7], dropped=[])
    with pytest.raises(ValueError, match="outside"):
        LabelMap.from_lists(road=[70000], dynamic=[], dropped=[])
