"""Ego poses per frame behind one interface: KISS-ICP on the clouds, or the poses recorded in the log.

A pose is the 4x4 sensor pose in the odometry (world) frame. ``PoseSource.pose`` raises ``OdometryFailure`` when
it cannot give one for a frame (ICP diverged, the log has no pose there); the caller skips that frame, calls
``reset`` and goes on, and ``KissIcpOdometry`` then restarts from the last good pose so the world frame stays one.
"""

from __future__ import annotations

import logging
from typing import Literal, Protocol

import numpy as np
from kiss_icp.config.parser import load_config
from kiss_icp.kiss_icp import KissICP
from kiss_icp.preprocess import Preprocessor
from numpy.typing import NDArray

from perception.errors import PerceptionError
from perception.reader import Frame

log = logging.getLogger(__name__)

OdometryName = Literal["kiss-icp", "log"]


class OdometryFailure(PerceptionError):
    """No pose for this frame (registration diverged or failed, or the log has none)."""


class PoseSource(Protocol):
    name: OdometryName

    def pose(self, frame: Frame) -> NDArray[np.float64]:
        """The sensor pose (4x4) of ``frame``; raises ``OdometryFailure``."""
        ...

    def reset(self) -> None:
        """Forget the registration state after a failure (the next frame starts a new track)."""
        ...

    def compensated(self, frame: Frame) -> NDArray[np.float64]:
        """``frame``'s points as seen at the time of the pose ``pose`` just gave for it (deskewed), same order."""
        ...


class KissIcpOdometry:
    """KISS-ICP frame-to-map registration. Config built as kiss-icp's own loader does (a bare ``KISSConfig``
    leaves ``voxel_size`` unset), then our settings applied."""

    name: OdometryName = "kiss-icp"

    def __init__(
        self,
        max_range_m: float = 100.0,
        min_range_m: float = 2.0,
        voxel_size_m: float | None = None,
        deskew: bool = False,
        max_threads: int = 0,
        max_step_m: float = 10.0,
    ) -> None:
        self.max_range_m = max_range_m
        self.min_range_m = min_range_m
        self.voxel_size_m = voxel_size_m if voxel_size_m is not None else max_range_m / 100.0
        self.deskew = deskew
        self.max_threads = max_threads
        self.max_step_m = max_step_m  # a larger jump between consecutive frames is a divergence
        self.resets = 0
        self._origin = np.eye(4)  # where the current track starts in the world frame
        self._last_world: NDArray[np.float64] | None = None
        self._icp = self._make()
        # Deskew only: a range window no point falls outside, so the output keeps every point in input order.
        self._deskewer = Preprocessor(np.inf, -1.0, True, max_threads)
        self._compensated: NDArray[np.float64] | None = None

    def _make(self) -> KissICP:
        config = load_config(None)
        config.data.max_range = self.max_range_m
        config.data.min_range = self.min_range_m
        config.data.deskew = self.deskew
        config.mapping.voxel_size = self.voxel_size_m
        config.registration.max_num_threads = self.max_threads
        return KissICP(config)

    def _stamps(self, frame: Frame) -> NDArray[np.float64] | None:
        """Per-point times for KISS-ICP's deskew, or None (deskew off, no times, or one time for all points)."""
        times = frame.point_times
        if not self.deskew or times is None or len(times) != len(frame.points) or len(times) == 0:
            return None
        stamps = np.asarray(times, dtype=np.float64)
        return stamps if float(stamps.max() - stamps.min()) > 0 else None

    def pose(self, frame: Frame) -> NDArray[np.float64]:
        """With per-point times (and ``deskew``) KISS-ICP moves every point to the sweep's latest time under the
        last frame-to-frame motion, so the pose is the sensor's at the end of the sweep (``compensated``)."""
        points = np.ascontiguousarray(frame.points, dtype=np.float64)
        stamps = self._stamps(frame)
        self._compensated = None
        if stamps is not None:
            # The same motion compensation register_frame applies, kept (range filter off) for the caller's BEV:
            # the deskewed points belong with the end-of-sweep pose, the raw ones do not.
            self._compensated = self._deskewer.preprocess(points, stamps, self._icp.last_delta)
        try:
            self._icp.register_frame(points, stamps if stamps is not None else np.zeros(0))
        except Exception as exc:  # the pybind layer raises RuntimeError / ValueError on degenerate input
            raise OdometryFailure(f"KISS-ICP failed on frame {frame.index}: {exc}") from exc
        world = self._origin @ self._icp.last_pose
        if not np.all(np.isfinite(world)):
            raise OdometryFailure(f"KISS-ICP gave a non-finite pose at frame {frame.index}")
        if self._last_world is not None:
            step = float(np.linalg.norm(world[:3, 3] - self._last_world[:3, 3]))
            if step > self.max_step_m:
                raise OdometryFailure(f"KISS-ICP jumped {step:.1f} m at frame {frame.index}")
        self._last_world = world
        return world

    def compensated(self, frame: Frame) -> NDArray[np.float64]:
        if self._compensated is not None and len(self._compensated) == len(frame.points):
            return self._compensated
        return frame.points

    def reset(self) -> None:
        self.resets += 1
        self._origin = self._last_world.copy() if self._last_world is not None else np.eye(4)
        self._icp = self._make()
        log.warning("KISS-ICP reset (%d so far); continuing from the last good pose", self.resets)


class LogOdometry:
    """Poses recorded in the log (``Frame.gt_pose``, interpolated by the reader to each cloud's time)."""

    name: OdometryName = "log"

    def __init__(self) -> None:
        self.resets = 0

    def pose(self, frame: Frame) -> NDArray[np.float64]:
        if frame.gt_pose is None:
            raise OdometryFailure(f"the log has no pose for frame {frame.index}")
        return np.asarray(frame.gt_pose, dtype=np.float64)

    def reset(self) -> None:
        self.resets += 1

    def compensated(self, frame: Frame) -> NDArray[np.float64]:
        return frame.points  # the log's pose is the one at the cloud's stamp: no deskew to match


def make_odometry(
    kind: OdometryName,
    max_range_m: float = 100.0,
    min_range_m: float = 2.0,
    voxel_size_m: float | None = None,
    deskew: bool = False,
    max_threads: int = 0,
) -> KissIcpOdometry | LogOdometry:
    if kind == "log":
        return LogOdometry()
    if kind == "kiss-icp":
        return KissIcpOdometry(max_range_m, min_range_m, voxel_size_m, deskew, max_threads)
    raise ValueError(f"unknown odometry {kind!r}; choose kiss-icp or log")


def pose_xy_yaw(pose: NDArray[np.float64]) -> tuple[float, float, float]:
    """Planar (x, y, yaw) of a 4x4 pose."""
    return float(pose[0, 3]), float(pose[1, 3]), float(np.arctan2(pose[1, 0], pose[0, 0]))
