"""Localised sweeps of a log with the path driven so far: what a road labeller sees, for training and scoring it.

``localised_sweeps`` reads a log, keeps points in the range band, localises each frame with the same pose sources
as ingestion and yields the sensor-frame points, intensities, labels (when the log has them) and the last
``path_m`` metres of path behind the sensor in its own frame. Ingestion does the same per frame inline; this
iterator exists so a labeller can be trained and evaluated on exactly what ingestion would hand it.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from perception.odometry import OdometryFailure, OdometryName, make_odometry
from perception.reader import Frame, open_log


@dataclass(frozen=True)
class Sweep:
    index: int
    points: NDArray[np.float64]  # (N, 3) sensor frame
    intensity: NDArray[np.float32] | None
    labels: NDArray[np.int64] | None
    path_xy: NDArray[np.float64]  # (M, 2) past positions in the sensor frame, the newest last
    pose: NDArray[np.float64]  # (4, 4) sensor pose in the odometry frame


class PathMemory:
    """The recent path in the world frame; ``in_frame(pose)`` gives it in a sensor frame (for ``path_xy``)."""

    def __init__(self, path_m: float = 40.0) -> None:
        self.path_m = path_m
        self._xy: deque[NDArray[np.float64]] = deque()
        self._length = 0.0

    def add(self, pose: NDArray[np.float64]) -> None:
        xy = pose[:2, 3].copy()
        if self._xy:
            self._length += float(np.hypot(*(xy - self._xy[-1])))
        self._xy.append(xy)
        while len(self._xy) > 2 and self._length - float(np.hypot(*(self._xy[1] - self._xy[0]))) > self.path_m:
            self._length -= float(np.hypot(*(self._xy[1] - self._xy[0])))
            self._xy.popleft()

    def in_frame(self, pose: NDArray[np.float64]) -> NDArray[np.float64]:
        if not self._xy:
            return np.zeros((0, 2))
        world = np.stack(list(self._xy))
        rot = pose[:2, :2]
        return (world - pose[:2, 3]) @ rot  # rows: R^T (p - t)


def in_range(frame: Frame, min_range_m: float, max_range_m: float) -> Frame:
    """``frame`` with only the points whose range lies in [min, max] (the band ingestion and KISS-ICP use)."""
    r2 = np.einsum("ij,ij->i", frame.points, frame.points)
    keep = (r2 >= min_range_m**2) & (r2 <= max_range_m**2)
    if keep.all():
        return frame
    return Frame(
        index=frame.index,
        timestamp_ns=frame.timestamp_ns,
        points=frame.points[keep],
        intensity=frame.intensity[keep] if frame.intensity is not None else None,
        labels=frame.labels[keep] if frame.labels is not None else None,
        gt_pose=frame.gt_pose,
        point_times=frame.point_times[keep] if frame.point_times is not None else None,
    )


def localised_sweeps(
    path: str | Path,
    odometry: OdometryName = "log",
    every: int = 1,
    min_range_m: float = 2.0,
    max_range_m: float = 100.0,
    min_points: int = 50,
    path_m: float = 40.0,
) -> Iterator[Sweep]:
    """Every ``every``-th localised sweep of ``path`` (all frames are localised; the others are only skipped in
    the output). Frames without a pose are skipped, as ingestion skips them."""
    if every < 1:
        raise ValueError(f"every must be at least 1, got {every}")
    source = make_odometry(odometry, max_range_m, min_range_m, None, False, 0)
    memory = PathMemory(path_m)
    with open_log(path, skip_invalid_frames=True) as reader:
        for n, raw in enumerate(reader):
            frame = in_range(raw, min_range_m, max_range_m)
            if len(frame.points) < min_points:
                continue
            try:
                pose = source.pose(frame)
            except OdometryFailure:
                source.reset()
                continue
            memory.add(pose)
            if n % every == 0:
                yield Sweep(frame.index, frame.points, frame.intensity, frame.labels, memory.in_frame(pose), pose)
