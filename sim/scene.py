"""The 3-D objects of a world as flat arrays, ready for vectorised ray casting.

Three primitive kinds cover a street scene: oriented boxes standing upright (buildings, car bodies, hedges, signs),
upright cylinders (tree trunks, poles) and upright ellipsoids (tree crowns). Each kind is a structure of arrays;
``label`` is the SemanticKITTI id and ``intensity`` the mean lidar return of the object.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

F = NDArray[np.float64]


@dataclass(kw_only=True)
class _Primitives:
    """What every primitive carries: its SemanticKITTI label and the mean lidar return of the object."""

    label: NDArray[np.int64]
    intensity: F


@dataclass
class Boxes(_Primitives):
    """Upright boxes: centre (cx, cy), half sizes (hx, hy) along the box axes, heading yaw, z from z0 to z1."""

    cx: F
    cy: F
    hx: F
    hy: F
    yaw: F
    z0: F
    z1: F

    @property
    def bound(self) -> F:
        """Radius of the bounding circle of each footprint."""
        return np.hypot(self.hx, self.hy)


@dataclass
class _Round(_Primitives):
    """A primitive round about a vertical axis at (cx, cy), radius r: its bounding circle is that radius."""

    cx: F
    cy: F
    r: F

    @property
    def bound(self) -> F:
        return self.r


@dataclass
class Cylinders(_Round):
    """Upright cylinders: axis at (cx, cy), radius r, z from z0 to z1."""

    z0: F
    z1: F


@dataclass
class Ellipsoids(_Round):
    """Upright ellipsoids of revolution: centre (cx, cy, cz), horizontal radius r, vertical half height h."""

    cz: F
    h: F

    @property
    def z0(self) -> F:
        return self.cz - self.h

    @property
    def z1(self) -> F:
        return self.cz + self.h


def _empty(kind: type) -> dict[str, list[float]]:
    return {f.name: [] for f in fields(kind)}


def _pack(kind: type, columns: dict[str, list[float]]) -> Boxes | Cylinders | Ellipsoids:
    arrays = {
        name: np.asarray(values, dtype=np.int64 if name == "label" else np.float64) for name, values in columns.items()
    }
    packed: Boxes | Cylinders | Ellipsoids = kind(**arrays)
    return packed


def concat_boxes(a: Boxes, b: Boxes) -> Boxes:
    return Boxes(**{f.name: np.concatenate([getattr(a, f.name), getattr(b, f.name)]) for f in fields(Boxes)})


class SceneBuilder:
    """Collects primitives one at a time, then packs them into arrays."""

    def __init__(self) -> None:
        self._boxes = _empty(Boxes)
        self._cylinders = _empty(Cylinders)
        self._ellipsoids = _empty(Ellipsoids)

    def box(
        self, cx: float, cy: float, hx: float, hy: float, yaw: float, z0: float, z1: float, label: int, intensity: float
    ) -> None:
        for name, value in zip(
            ("cx", "cy", "hx", "hy", "yaw", "z0", "z1", "label", "intensity"),
            (cx, cy, hx, hy, yaw, z0, z1, label, intensity),
            strict=True,
        ):
            self._boxes[name].append(value)

    def cylinder(self, cx: float, cy: float, r: float, z0: float, z1: float, label: int, intensity: float) -> None:
        for name, value in zip(
            ("cx", "cy", "r", "z0", "z1", "label", "intensity"), (cx, cy, r, z0, z1, label, intensity), strict=True
        ):
            self._cylinders[name].append(value)

    def ellipsoid(self, cx: float, cy: float, cz: float, r: float, h: float, label: int, intensity: float) -> None:
        for name, value in zip(
            ("cx", "cy", "cz", "r", "h", "label", "intensity"), (cx, cy, cz, r, h, label, intensity), strict=True
        ):
            self._ellipsoids[name].append(value)

    def build(self) -> Scene:
        boxes = _pack(Boxes, self._boxes)
        cylinders = _pack(Cylinders, self._cylinders)
        ellipsoids = _pack(Ellipsoids, self._ellipsoids)
        assert isinstance(boxes, Boxes) and isinstance(cylinders, Cylinders) and isinstance(ellipsoids, Ellipsoids)
        return Scene(boxes, cylinders, ellipsoids)


@dataclass
class Scene:
    boxes: Boxes
    cylinders: Cylinders
    ellipsoids: Ellipsoids

    @property
    def count(self) -> int:
        return len(self.boxes.cx) + len(self.cylinders.cx) + len(self.ellipsoids.cx)


def empty_boxes() -> Boxes:
    packed = _pack(Boxes, _empty(Boxes))
    assert isinstance(packed, Boxes)
    return packed
