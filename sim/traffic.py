"""Moving cars: other vehicles driving their own random routes, as boxes labelled moving-car at any time."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim.labels import REFLECTIVITY, Label
from sim.network import RoadNetwork
from sim.route import Route, plan_route
from sim.scene import Boxes, empty_boxes
from sim.surface import Surface

EGO_CLEARANCE_M = 4.5  # a car this close to the sensor would overlap the ego car: leave it out of that scan


@dataclass
class Traffic:
    routes: list[Route]
    length: NDArray[np.float64]
    width: NDArray[np.float64]
    height: NDArray[np.float64]
    intensity: NDArray[np.float64]
    surface: Surface

    @classmethod
    def spawn(
        cls,
        network: RoadNetwork,
        surface: Surface,
        rng: np.random.Generator,
        count: int,
        duration_s: float,
        near_xy: tuple[float, float],
        radius_m: float = 250.0,
    ) -> Traffic:
        """``count`` cars starting on two-way roads within ``radius_m`` of ``near_xy``, so the ego meets them."""
        mids = np.array([e.points[len(e.points) // 2] for e in network.edges])
        close = [
            k
            for k, e in enumerate(network.edges)
            if not e.profile.oneway and np.hypot(*(mids[k] - np.asarray(near_xy))) < radius_m
        ] or [k for k, e in enumerate(network.edges) if not e.profile.oneway]
        routes = []
        for _ in range(count if close else 0):
            start = (int(rng.choice(close)), bool(rng.random() < 0.5))
            routes.append(
                plan_route(network, rng, duration_s, v_min=4.0, v_max=float(rng.uniform(9.0, 14.0)), start=start)
            )
        refl = REFLECTIVITY[Label.MOVING_CAR]
        return cls(
            routes,
            rng.uniform(3.9, 4.9, len(routes)),
            rng.uniform(1.7, 1.95, len(routes)),
            rng.uniform(1.4, 1.7, len(routes)),
            np.clip(refl.mean + refl.spread * rng.standard_normal(len(routes)), 0.05, 1.0),
            surface,
        )

    def boxes_at(self, t: float, ego_xy: tuple[float, float]) -> Boxes:
        """Each car as a body box and a cabin box at time ``t`` (cars next to the ego sensor left out)."""
        if not self.routes:
            return empty_boxes()
        poses = np.array([r.poses(np.array([t]))[:3] for r in self.routes])[:, :, 0]
        x, y, yaw = poses[:, 0], poses[:, 1], poses[:, 2]
        keep = np.hypot(x - ego_xy[0], y - ego_xy[1]) > EGO_CLEARANCE_M
        x, y, yaw = x[keep], y[keep], yaw[keep]
        length, width, height, refl = self.length[keep], self.width[keep], self.height[keep], self.intensity[keep]
        z0 = self.surface.height_at(x, y).astype(np.float64)
        cab_x = x - 0.15 * length * np.cos(yaw)
        cab_y = y - 0.15 * length * np.sin(yaw)
        n = len(x)
        return Boxes(
            cx=np.concatenate([x, cab_x]),
            cy=np.concatenate([y, cab_y]),
            hx=np.concatenate([length / 2, length * 0.27]),
            hy=np.concatenate([width / 2, width * 0.45]),
            yaw=np.concatenate([yaw, yaw]),
            z0=np.concatenate([z0 + 0.25, z0 + 0.95]),
            z1=np.concatenate([z0 + 0.95, z0 + height]),
            label=np.full(2 * n, int(Label.MOVING_CAR), dtype=np.int64),
            intensity=np.concatenate([refl, refl]),
        )
