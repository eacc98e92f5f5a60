"""Ego and traffic routes: they stay on the road, keep to the speed range, turn through junctions."""

from __future__ import annotations

import numpy as np
import pytest

from sim.route import plan_route
from sim.traffic import Traffic
from sim.world import generate_world


def test_ego_route_stays_on_the_road_within_speed_limits_and_turns() -> None:
    world = generate_world("suburban", 2, size_m=400.0)
    route = plan_route(world.network, np.random.default_rng(0), 60.0, 5.0, 15.0, start_speed=5.0)
    assert route.duration_s >= 60.0
    t = np.arange(0.0, 60.0, 0.1)
    x, y, yaw, v = route.poses(t)
    assert world.on_road(x, y).mean() > 0.99
    assert v.min() >= 5.0 - 1e-6 and v.max() <= 15.0 + 1e-6
    step = np.hypot(np.diff(x), np.diff(y))
    assert np.allclose(step / 0.1, (v[1:] + v[:-1]) / 2, rtol=0.1, atol=0.2)  # poses advance at the speed
    heading = np.arctan2(np.diff(y), np.diff(x))
    mid_yaw = np.angle(np.exp(1j * yaw[:-1]) + np.exp(1j * yaw[1:]))
    assert np.quantile(np.abs(np.angle(np.exp(1j * (heading - mid_yaw)))), 0.99) < 0.05  # yaw follows travel
    assert np.ptp(np.unwrap(yaw)) > np.pi / 3  # it turned somewhere


@pytest.mark.parametrize("style", ["grid", "suburban", "rural"])
def test_routes_turn_like_a_car_no_spinning_through_junctions_or_bulbs(style: str) -> None:
    # Lane paths used to be butted together at junctions: a right turn doubled back and the ego spun through
    # the cusp at over 300 deg/s, which KISS-ICP cannot follow. Calm turns at 5 m/s stay well under 90 deg/s.
    for seed in range(3):
        world = generate_world(style, seed, size_m=400.0)
        route = plan_route(world.network, np.random.default_rng(seed), 40.0, 5.0, 15.0, start_speed=5.0)
        t = np.arange(0.0, 40.0, 0.1)
        x, y, yaw, _ = route.poses(t)
        rate = np.abs(np.diff(np.unwrap(yaw))) / 0.1
        assert np.degrees(rate.max()) < 90.0, (style, seed)
        assert world.on_road(x, y).mean() > 0.98


def test_traffic_cars_move_along_their_lanes() -> None:
    world = generate_world("grid", 2, size_m=400.0)
    traffic = Traffic.spawn(world.network, world.surface, np.random.default_rng(1), 8, 10.0, (200.0, 200.0))
    far = (-1e6, -1e6)
    now, later = traffic.boxes_at(2.0, far), traffic.boxes_at(3.0, far)
    bodies = len(now.cx) // 2
    moved = np.hypot(later.cx[:bodies] - now.cx[:bodies], later.cy[:bodies] - now.cy[:bodies])
    assert bodies == 8 and (moved > 2.0).all() and (moved < 16.0).all()
    assert world.on_road(now.cx, now.cy).all()
    assert (now.label == 252).all()
    # A car next to the ego sensor is left out rather than swallowing the sensor.
    near = traffic.boxes_at(2.0, (float(now.cx[0]), float(now.cy[0])))
    assert len(near.cx) == len(now.cx) - 2
