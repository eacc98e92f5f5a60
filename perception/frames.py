"""Coordinate frames from a log's ``/tf`` and ``/tf_static``: a ``TfTree`` of 4x4 transforms, looked up by chain.

tf's convention: a ``TransformStamped`` with ``header.frame_id`` = parent and ``child_frame_id`` = child maps points
in the child frame into the parent frame (``p_parent = T @ p_child``); each frame has at most one parent, so the
frames form a forest and any two frames of one tree are joined through their common ancestor.

Static transforms hold for the whole log. Dynamic ones (a mount that is re-published, rarely changing) are taken at
the latest time at or before the lookup time; each edge keeps only its recent history, so memory stays bounded
whatever the log's length (lookups come in cloud order, a few messages behind the newest transform).

Example::

    tree = TfTree()
    tree.add("base_link", "lidar", transform(translation=(0, 0, 1.8)), static=True)
    points_base = apply(tree.lookup("base_link", "lidar", t_ns), points_lidar)
"""

from __future__ import annotations

import bisect
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from perception.errors import InvalidExtrinsicsError, TfCycleError, TransformNotFoundError
from perception.rosmsg import quaternion_to_rotation

# Schemas read as tf messages: (schema name, message encoding). ROS 1's TFMessage has the same fields.
TF_SCHEMAS = {
    ("tf2_msgs/msg/TFMessage", "cdr"),
    ("tf2_msgs/TFMessage", "cdr"),
    ("tf2_msgs/TFMessage", "ros1"),
}
STATIC_TOPIC_SUFFIX = "tf_static"  # /tf_static (and namespaced copies such as /robot/tf_static)
DEFAULT_VEHICLE_FRAME = "base_link"
# History kept per dynamic edge: lookups trail the newest message by at most a few clouds.
_MAX_HISTORY = 256

Transform = NDArray[np.float64]  # 4x4 homogeneous, maps child-frame points into the parent frame


def normalise_frame(frame_id: str) -> str:
    """ROS 1 frame ids may carry a leading slash (``/base_link``); tf2 drops it, and so do we."""
    return frame_id.strip().lstrip("/")


def transform(
    translation: Sequence[float] = (0.0, 0.0, 0.0), quaternion: Sequence[float] = (0.0, 0.0, 0.0, 1.0)
) -> Transform:
    """4x4 transform from a translation and an (x, y, z, w) quaternion (normalised; zero or non-finite raises
    ``ValueError``)."""
    out = np.eye(4)
    out[:3, :3] = quaternion_to_rotation(*(float(q) for q in quaternion))
    out[:3, 3] = [float(v) for v in translation]
    if not np.all(np.isfinite(out)):
        raise ValueError("transform translation is not finite")
    return out


@dataclass(frozen=True)
class Extrinsics:
    """Where the lidar sits on the vehicle, for a log without tf: the sensor frame's origin in the vehicle frame
    (metres) and its roll, pitch, yaw (degrees, about x, y, z; ROS's fixed-axis convention: R = Rz Ry Rx)."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0

    def matrix(self) -> Transform:
        """The 4x4 transform mapping sensor-frame points into the vehicle frame."""
        r, p, y = np.radians([self.roll, self.pitch, self.yaw])
        rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
        ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
        rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
        out = np.eye(4)
        out[:3, :3] = rz @ ry @ rx
        out[:3, 3] = (self.x, self.y, self.z)
        return out

    def __str__(self) -> str:
        return ",".join(f"{v:g}" for v in (self.x, self.y, self.z, self.roll, self.pitch, self.yaw))


def parse_extrinsics(text: str) -> Extrinsics:
    """``"x,y,z,roll,pitch,yaw"`` (metres, degrees; spaces allowed) as ``Extrinsics``. Raises
    ``InvalidExtrinsicsError`` for anything but six finite numbers."""
    parts = [part.strip() for part in str(text).split(",")]
    try:
        values = [float(part) for part in parts]
    except ValueError:
        values = []
    if len(values) != 6 or not all(np.isfinite(values)):
        raise InvalidExtrinsicsError(
            f"extrinsics must be six numbers x,y,z,roll,pitch,yaw (metres, degrees), got {text!r}"
        )
    return Extrinsics(*values)


def invert(t: Transform) -> Transform:
    """Inverse of a rigid transform (rotation transposed), exact to rounding, cheaper than a general inverse."""
    out = np.eye(4)
    out[:3, :3] = t[:3, :3].T
    out[:3, 3] = -(t[:3, :3].T @ t[:3, 3])
    return out


def apply(t: Transform, points: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 3) points mapped by ``t``."""
    return np.asarray(points @ t[:3, :3].T + t[:3, 3], dtype=np.float64)


@dataclass
class _Edge:
    """The transform of one child in its parent: static, or a short time-ordered history."""

    parent: str
    static: Transform | None = None
    times: deque[int] = field(default_factory=lambda: deque(maxlen=_MAX_HISTORY))
    transforms: deque[Transform] = field(default_factory=lambda: deque(maxlen=_MAX_HISTORY))

    def at(self, t_ns: int | None) -> Transform | None:
        if self.static is not None:
            return self.static
        if not self.times:
            return None
        if t_ns is None:
            return self.transforms[-1]
        i = bisect.bisect_right(self.times, t_ns)  # deques support bisect through indexing
        return self.transforms[i - 1] if i > 0 else None


class TfTree:
    """Frames and the transforms between them, as a log's tf messages describe them."""

    def __init__(self) -> None:
        self._edges: dict[str, _Edge] = {}

    @property
    def frames(self) -> set[str]:
        return set(self._edges) | {e.parent for e in self._edges.values()}

    def add(self, parent: str, child: str, t: Transform, t_ns: int = 0, static: bool = False) -> None:
        """Record ``parent`` → ``child`` (maps child points into parent). A child given a new parent is re-parented
        (tf allows one parent per frame; the newest message wins). Out-of-order dynamic messages are dropped."""
        parent, child = normalise_frame(parent), normalise_frame(child)
        if not parent or not child or parent == child:
            raise ValueError(f"transform {parent!r} -> {child!r} needs two distinct, non-empty frame ids")
        edge = self._edges.get(child)
        if edge is None or edge.parent != parent:
            edge = self._edges[child] = _Edge(parent)
        if static:
            edge.static = t
            edge.times.clear()
            edge.transforms.clear()
        elif edge.static is None and (not edge.times or t_ns > edge.times[-1]):
            edge.times.append(int(t_ns))
            edge.transforms.append(t)

    def lookup(self, parent: str, child: str, t_ns: int | None = None) -> Transform:
        """The transform mapping ``child``-frame points into ``parent`` at ``t_ns`` (None: the latest), composed
        along the chain through their common ancestor. Raises ``TransformNotFoundError`` (naming both frames) when
        no chain joins them or a dynamic link has no transform at or before ``t_ns``, ``TfCycleError`` when the
        parents loop."""
        parent, child = normalise_frame(parent), normalise_frame(child)
        if parent == child:
            return np.eye(4)
        up_child = self._to_root(child)
        up_parent = self._to_root(parent)
        ancestors = {frame: i for i, frame in enumerate(f for f, _ in up_parent)}
        common = next((i for i, (frame, _) in enumerate(up_child) if frame in ancestors), None)
        if common is None:
            known = ", ".join(sorted(self.frames)) or "none"
            raise TransformNotFoundError(
                f"no transform from frame {child!r} to frame {parent!r}: tf does not connect them (frames: {known})"
            )
        # Both chains climb to the common ancestor: ancestor <- child and ancestor <- parent.
        ancestor = up_child[common][0]
        ancestor_from_child = self._compose(up_child[:common], t_ns, parent, child)
        ancestor_from_parent = self._compose(up_parent[: ancestors[ancestor]], t_ns, parent, child)
        return invert(ancestor_from_parent) @ ancestor_from_child

    def _to_root(self, frame: str) -> list[tuple[str, _Edge | None]]:
        """[(frame, its edge to the next frame up), ...] ending at the root (edge None)."""
        chain: list[tuple[str, _Edge | None]] = []
        seen: set[str] = set()
        while True:
            if frame in seen:
                loop = " -> ".join([f for f, _ in chain] + [frame])
                raise TfCycleError(f"tf frames form a cycle: {loop}")
            seen.add(frame)
            edge = self._edges.get(frame)
            chain.append((frame, edge))
            if edge is None:
                return chain
            frame = edge.parent

    @staticmethod
    def _compose(steps: list[tuple[str, _Edge | None]], t_ns: int | None, parent: str, child: str) -> Transform:
        """The product of the steps' transforms, first step innermost: the top frame from the first frame."""
        out = np.eye(4)
        for frame, edge in steps:
            assert edge is not None  # only the root has no edge, and it is never a step
            step = edge.at(t_ns)
            if step is None:
                raise TransformNotFoundError(
                    f"no transform from frame {child!r} to frame {parent!r} at t={t_ns} ns: the link "
                    f"{edge.parent!r} -> {frame!r} is only published later"
                )
            out = step @ out
        return out


def tf_transforms(message: Any) -> Iterator[tuple[str, str, Transform, int]]:
    """(parent, child, transform, stamp ns) of each transform of a decoded TFMessage (ROS 2 or ROS 1 fields).
    Raises ``ValueError`` on an unusable transform (zero quaternion, non-finite values, empty frame ids)."""
    for stamped in message.transforms:
        stamp = stamped.header.stamp
        if hasattr(stamp, "secs"):  # ROS 1 (genpy) time
            ns = int(stamp.secs) * 1_000_000_000 + int(stamp.nsecs)
        else:
            ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
        tr, q = stamped.transform.translation, stamped.transform.rotation
        t = transform((tr.x, tr.y, tr.z), (q.x, q.y, q.z, q.w))
        yield str(stamped.header.frame_id), str(stamped.child_frame_id), t, ns
