"""Times, frame ids and poses of decoded log messages, and the pose track a cloud's pose is interpolated from.

The decoders of ROS 2 (CDR), ROS 1 and Foxglove (protobuf) messages name these fields differently; the helpers here
read all of them, so the reader and ``pwm inspect`` treat every supported message type alike.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
from numpy.typing import NDArray

from perception.pointfields import DecodedCloud
from perception.rosmsg import quaternion_to_rotation, rotation_to_quaternion

# Poses further than this from a cloud's time are not used for it.
MAX_POSE_GAP_NS = 250_000_000


def frame_id(message: Any) -> str:
    """``header.frame_id`` of a ROS message, ``frame_id`` of a Foxglove one; "" when it has none."""
    header = getattr(message, "header", None)
    frame = getattr(header, "frame_id", None) if header is not None else getattr(message, "frame_id", None)
    return frame if isinstance(frame, str) else ""


def stamp_ns(message: Any) -> int | None:
    """Header time of a ROS message or a Foxglove timestamp, None when unset (then the log time is used)."""
    if isinstance(message, DecodedCloud):
        return message.stamp_ns
    try:
        if hasattr(message, "header") and hasattr(message.header.stamp, "secs"):  # ROS 1 (genpy) time
            ns = int(message.header.stamp.secs) * 1_000_000_000 + int(message.header.stamp.nsecs)
        elif hasattr(message, "header"):
            ns = int(message.header.stamp.sec) * 1_000_000_000 + int(message.header.stamp.nanosec)
        elif hasattr(message, "timestamp"):
            ns = int(message.timestamp.seconds) * 1_000_000_000 + int(message.timestamp.nanos)
        else:
            return None
    except (AttributeError, TypeError, ValueError):
        return None
    return ns if ns > 0 else None


def decoded_pose(message: Any) -> NDArray[np.float64] | None:
    """4x4 pose from a decoded nav_msgs/Odometry or foxglove.PoseInFrame; None when unusable (NaN, zero quat)."""
    try:
        pose = message.pose.pose if hasattr(message.pose, "pose") else message.pose
        p, q = pose.position, pose.orientation
        rotation = quaternion_to_rotation(float(q.x), float(q.y), float(q.z), float(q.w))
        translation = np.array([float(p.x), float(p.y), float(p.z)])
    except (AttributeError, TypeError, ValueError):
        return None
    if not np.all(np.isfinite(translation)):
        return None
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = translation
    return out


class PoseTrack:
    """Recent poses by time; interpolated (linear translation, normalised-lerp rotation) at a cloud's time. Keeps
    at most ``keep`` poses: clouds wait only a few messages for the pose after them."""

    def __init__(self, keep: int = 64) -> None:
        self._times: deque[int] = deque()
        self._poses: deque[NDArray[np.float64]] = deque()
        self._keep = keep
        self.latest_ns = -1

    def add(self, t_ns: int, pose: NDArray[np.float64]) -> None:
        if self._times and t_ns <= self._times[-1]:
            return  # out of order or duplicate: the interpolation needs increasing times
        self._times.append(t_ns)
        self._poses.append(pose)
        self.latest_ns = t_ns
        while len(self._times) > self._keep:
            self._times.popleft()
            self._poses.popleft()

    def at(self, t_ns: int) -> NDArray[np.float64] | None:
        if not self._times:
            return None
        times = np.fromiter(self._times, dtype=np.int64, count=len(self._times))
        i = int(np.searchsorted(times, t_ns))
        if i < len(times) and times[i] == t_ns:
            return self._poses[i].copy()
        if i == 0 or i == len(times):
            nearest = 0 if i == 0 else len(times) - 1
            return self._poses[nearest].copy() if abs(int(times[nearest]) - t_ns) <= MAX_POSE_GAP_NS else None
        t0, t1 = int(times[i - 1]), int(times[i])
        if min(t_ns - t0, t1 - t_ns) > MAX_POSE_GAP_NS:
            return None
        w = (t_ns - t0) / (t1 - t0)
        a, b = self._poses[i - 1], self._poses[i]
        qa, qb = np.array(rotation_to_quaternion(a[:3, :3])), np.array(rotation_to_quaternion(b[:3, :3]))
        if float(qa @ qb) < 0:
            qb = -qb
        q = (1 - w) * qa + w * qb
        out = np.eye(4)
        out[:3, :3] = quaternion_to_rotation(*q)
        out[:3, 3] = (1 - w) * a[:3, 3] + w * b[:3, 3]
        return out
