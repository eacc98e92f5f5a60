"""Plane polylines: arc length, resampling, tangents, lateral offsets and smoothing, all vectorised.

A polyline is an ``(N, 2)`` float64 array of points in world metres. Everything the road network, the surface
raster and the ego route need from curves goes through here.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import gaussian_filter1d

Points = NDArray[np.float64]


def arc_length(points: Points) -> NDArray[np.float64]:
    """Cumulative distance along the polyline, starting at 0 (length N)."""
    if len(points) < 2:
        return np.zeros(len(points))
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def length(points: Points) -> float:
    return float(arc_length(points)[-1]) if len(points) else 0.0


def resample(points: Points, step: float) -> Points:
    """Points spaced ``step`` metres apart along the polyline (end points kept)."""
    s = arc_length(points)
    total = s[-1]
    if total <= 0:
        return points[:1].copy()
    count = max(int(np.ceil(total / step)), 1) + 1
    at = np.linspace(0.0, total, count)
    return np.stack([np.interp(at, s, points[:, 0]), np.interp(at, s, points[:, 1])], axis=1)


def sample_at(points: Points, at: NDArray[np.float64]) -> Points:
    """Points at arc lengths ``at`` (clamped to the polyline)."""
    s = arc_length(points)
    return np.stack([np.interp(at, s, points[:, 0]), np.interp(at, s, points[:, 1])], axis=1)


def tangents(points: Points) -> Points:
    """Unit tangents (central differences; one-sided at the ends)."""
    if len(points) < 2:
        return np.tile([1.0, 0.0], (len(points), 1))
    d = np.gradient(points, axis=0)
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    return d / np.maximum(norm, 1e-12)


def left_normals(points: Points) -> Points:
    t = tangents(points)
    return np.stack([-t[:, 1], t[:, 0]], axis=1)


def offset(points: Points, distance: float) -> Points:
    """The polyline shifted ``distance`` metres to its left (negative: to the right)."""
    return points + distance * left_normals(points)


def quadratic_bezier(p0: Points, control: Points, p1: Points, step: float) -> Points:
    """A quadratic Bezier from ``p0`` to ``p1`` pulled towards ``control``, sampled about every ``step`` metres."""
    chord = float(np.linalg.norm(np.asarray(p1) - np.asarray(p0))) + float(
        np.linalg.norm(np.asarray(control) - np.asarray(p0))
    )
    count = max(int(np.ceil(chord / step)), 2) + 1
    u = np.linspace(0.0, 1.0, count)[:, None]
    return np.asarray((1 - u) ** 2 * p0 + 2 * (1 - u) * u * control + u**2 * p1, dtype=np.float64)


def smooth(points: Points, sigma_m: float, step: float) -> Points:
    """Gaussian smoothing of a polyline resampled at ``step``; the end points stay where they were."""
    dense = resample(points, step)
    if len(dense) < 5 or sigma_m <= 0:
        return dense
    out = gaussian_filter1d(dense, sigma=sigma_m / step, axis=0, mode="nearest")
    out[0], out[-1] = dense[0], dense[-1]
    return np.asarray(out, dtype=np.float64)


def curvature(points: Points) -> NDArray[np.float64]:
    """Unsigned curvature (1/m) at each point, from the turn of the tangent per metre."""
    if len(points) < 3:
        return np.zeros(len(points))
    t = tangents(points)
    heading = np.unwrap(np.arctan2(t[:, 1], t[:, 0]))
    s = arc_length(points)
    ds = np.gradient(s)
    return np.abs(np.gradient(heading) / np.maximum(ds, 1e-9))
