"""Decoding packed point-cloud bytes (ROS 2 ``sensor_msgs/msg/PointCloud2`` and ``foxglove.PointCloud``) into numpy.

Fields are read through one numpy structured dtype built from (name, offset, type) with the message's point step
as item size and its endianness, viewed over the message bytes without copying; rows honour ``row_step`` padding.
Every length is checked against the others before a byte is interpreted. ROS and Foxglove number their field types
differently (``ROS_TYPES`` vs ``FOXGLOVE_TYPES``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from perception.errors import InvalidPointCloudError

# sensor_msgs/PointField datatype codes.
ROS_TYPES: dict[int, np.dtype[Any]] = {
    1: np.dtype(np.int8),
    2: np.dtype(np.uint8),
    3: np.dtype(np.int16),
    4: np.dtype(np.uint16),
    5: np.dtype(np.int32),
    6: np.dtype(np.uint32),
    7: np.dtype(np.float32),
    8: np.dtype(np.float64),
}
# foxglove.PackedElementField.NumericType codes (0 is UNKNOWN).
FOXGLOVE_TYPES: dict[int, np.dtype[Any]] = {
    1: np.dtype(np.uint8),
    2: np.dtype(np.int8),
    3: np.dtype(np.uint16),
    4: np.dtype(np.int16),
    5: np.dtype(np.uint32),
    6: np.dtype(np.int32),
    7: np.dtype(np.float32),
    8: np.dtype(np.float64),
}

# Field names recognised for each role, first match wins.
INTENSITY_NAMES = ("intensity", "i", "reflectivity", "reflectance")
LABEL_NAMES = ("label", "semantic", "class")
TIME_NAMES = ("t", "time", "timestamp", "time_offset", "offset_time")

# SemanticKITTI packs the instance id in the upper 16 bits of the label.
SEMANTIC_MASK = 0xFFFF


@dataclass(frozen=True)
class FieldSpec:
    """One packed field: ``count`` consecutive values of ``dtype`` starting ``offset`` bytes into a point."""

    name: str
    offset: int
    dtype: np.dtype[Any]
    count: int = 1

    @property
    def end(self) -> int:
        return self.offset + self.dtype.itemsize * self.count


@dataclass
class DecodedCloud:
    """Points of one message. ``times`` are per-point times in seconds since the sweep's earliest point (see
    ``sweep_times_s``), None when the cloud has no time field or all its points share one time."""

    points: NDArray[np.float64]
    intensity: NDArray[np.float32] | None
    labels: NDArray[np.int64] | None
    times: NDArray[np.float64] | None
    stamp_ns: int | None = None  # the message's own time stamp, when it has one


def fields_from_codes(
    raw: Sequence[tuple[str, int, int, int]], type_table: dict[int, np.dtype[Any]], source: str
) -> list[FieldSpec]:
    """(name, offset, type code, count) tuples to field specs, refusing unknown codes and bad counts."""
    specs: list[FieldSpec] = []
    seen: set[str] = set()
    for name, offset, code, count in raw:
        dtype = type_table.get(int(code))
        if dtype is None:
            raise InvalidPointCloudError(f"{source} field {name!r} has unknown datatype code {code}")
        if count < 1:
            raise InvalidPointCloudError(f"{source} field {name!r} has count {count}")
        if offset < 0:
            raise InvalidPointCloudError(f"{source} field {name!r} has negative offset {offset}")
        if name in seen:
            raise InvalidPointCloudError(f"{source} field {name!r} appears twice")
        seen.add(name)
        specs.append(FieldSpec(str(name), int(offset), dtype, int(count)))
    return specs


def decode_packed(
    data: bytes | bytearray | memoryview,
    fields: Sequence[FieldSpec],
    point_step: int,
    width: int,
    height: int = 1,
    row_step: int | None = None,
    big_endian: bool = False,
    max_points: int = 10_000_000,
) -> DecodedCloud:
    """Decode ``height`` rows of ``width`` packed points, each ``point_step`` bytes, rows ``row_step`` bytes apart."""
    names = {f.name: f for f in fields}
    missing = [axis for axis in ("x", "y", "z") if axis not in names]
    if missing:
        raise InvalidPointCloudError(f"point cloud has no {'/'.join(missing)} field (fields: {sorted(names)})")
    if point_step <= 0:
        raise InvalidPointCloudError(f"point_step must be positive, got {point_step}")
    widest = max(f.end for f in fields)
    if point_step < widest:
        raise InvalidPointCloudError(f"point_step {point_step} is smaller than its fields ({widest} bytes)")
    if width < 0 or height < 0:
        raise InvalidPointCloudError(f"negative cloud size {width} x {height}")
    n_points = width * height
    if n_points > max_points:
        raise InvalidPointCloudError(f"cloud declares {n_points} points, more than the cap of {max_points}")
    if row_step is None:
        row_step = width * point_step
    if row_step < width * point_step:
        raise InvalidPointCloudError(f"row_step {row_step} is smaller than width x point_step ({width * point_step})")
    expected = row_step * height
    if len(data) != expected:
        raise InvalidPointCloudError(
            f"data holds {len(data)} bytes but height x row_step is {expected} "
            f"({height} x {row_step}; width {width}, point_step {point_step})"
        )
    order: Literal["<", ">"] = ">" if big_endian else "<"
    wanted = [names[n] for n in _wanted_names(names)]
    spec: dict[str, Any] = {
        "names": [f.name for f in wanted],
        "formats": [
            f.dtype.newbyteorder(order) if f.count == 1 else (f.dtype.newbyteorder(order), (f.count,)) for f in wanted
        ],
        "offsets": [f.offset for f in wanted],
        "itemsize": point_step,
    }
    dtype = np.dtype(spec)  # type: ignore[call-overload]
    if n_points == 0:
        return DecodedCloud(np.zeros((0, 3)), None, None, None)
    # A strided view: no copy of the message bytes, padding between rows skipped.
    packed = np.ndarray(shape=(height, width), dtype=dtype, buffer=data, strides=(row_step, point_step))
    packed = packed.reshape(-1)  # a view when rows are contiguous, a copy of the wanted fields otherwise

    def column(name: str) -> NDArray[Any]:
        values = packed[name]
        return values[:, 0] if values.ndim == 2 else values

    points = np.empty((n_points, 3), dtype=np.float64)
    points[:, 0] = column("x")
    points[:, 1] = column("y")
    points[:, 2] = column("z")
    intensity = _first(names, INTENSITY_NAMES)
    labels = _first(names, LABEL_NAMES)
    times = _first(names, TIME_NAMES)
    label_values: NDArray[np.int64] | None = None
    if labels is not None:
        raw = column(labels)
        if raw.dtype.kind == "f":
            raw = np.nan_to_num(raw, nan=0.0, posinf=0.0, neginf=0.0)
        label_values = (raw.astype(np.int64) & SEMANTIC_MASK).astype(np.int64)
    return DecodedCloud(
        points=points,
        intensity=None if intensity is None else column(intensity).astype(np.float32),
        labels=label_values,
        times=None if times is None else sweep_times_s(column(times), times),
    )


# A lidar sweep lasts well under this (10 Hz: 0.1 s, the slowest common spin 5 Hz: 0.2 s); a time field whose
# spread fits no unit below it is not a per-point time.
MAX_SWEEP_S = 1.0
# Units tried, coarsest first: seconds (Velodyne, Hesai float times), milli- and microseconds, nanoseconds (Ouster
# ``t``, Livox ``timestamp``). Integer fields are never seconds: a whole-second count cannot time one sweep's points.
_TIME_UNITS_S = (1.0, 1e-3, 1e-6, 1e-9)


def sweep_times_s(values: NDArray[Any], name: str = "t") -> NDArray[np.float64] | None:
    """Per-point times (relative to anything: sweep start, first point, or absolute epoch time) in seconds since
    the sweep's earliest point. The unit is the coarsest of s, ms, us, ns in which the values' spread is a plausible
    sweep (at most ``MAX_SWEEP_S``); None when all points share one time (nothing to deskew with).

    Raises ``InvalidPointCloudError`` for non-finite times or a spread that is no sweep in any unit.
    """
    if values.size == 0:
        return None
    if values.dtype.kind == "f" and not np.all(np.isfinite(values)):
        raise InvalidPointCloudError(f"per-point time field {name!r} holds NaN or infinite values")
    earliest = values.min()
    # Subtract as integers first (exact: absolute ns do not fit a float64's mantissa), in uint64: every difference
    # from the earliest value fits there, where in int64 a spread past 2**63 wrapped round to a small or negative
    # one and passed for a sweep (or for no times). A float spread past float64's range is inf, refused below.
    if values.dtype.kind in "iu":
        offsets = (values.astype(np.uint64) - np.asarray(earliest).astype(np.uint64)).astype(np.float64)
    else:
        with np.errstate(over="ignore"):
            offsets = values.astype(np.float64) - float(earliest)
    spread = float(offsets.max())
    if spread == 0.0:
        return None
    units = _TIME_UNITS_S[1:] if values.dtype.kind in "iu" else _TIME_UNITS_S
    for unit in units:
        if spread * unit <= MAX_SWEEP_S:
            scaled: NDArray[np.float64] = offsets * unit
            return scaled
    raise InvalidPointCloudError(
        f"per-point time field {name!r} spans {spread:g} (as stored), more than a {MAX_SWEEP_S:g} s sweep in "
        "any unit from seconds to nanoseconds"
    )


def decode_pointcloud2(message: Any, max_points: int = 10_000_000) -> DecodedCloud:
    """Decode a ``sensor_msgs/msg/PointCloud2`` as decoded by ``mcap_ros2`` (attribute access)."""
    try:
        raw = [(f.name, int(f.offset), int(f.datatype), int(f.count)) for f in message.fields]
        data = message.data
        point_step, row_step = int(message.point_step), int(message.row_step)
        width, height, big_endian = int(message.width), int(message.height), bool(message.is_bigendian)
    except (AttributeError, TypeError, ValueError) as exc:
        raise InvalidPointCloudError(f"not a PointCloud2 message: {exc}") from exc
    if isinstance(data, list):  # a decoder that produced a list of ints
        data = bytes(data)
    fields = fields_from_codes(raw, ROS_TYPES, "PointCloud2")
    return decode_packed(data, fields, point_step, width, height, row_step, big_endian, max_points)


def decode_foxglove_pointcloud(message: Any, max_points: int = 10_000_000) -> DecodedCloud:
    """Decode a ``foxglove.PointCloud`` protobuf (always little-endian, no rows).

    Points are returned in the cloud's parent frame: the message ``pose`` (origin of the cloud) is applied.
    """
    try:
        raw = [(f.name, int(f.offset), int(f.type), 1) for f in message.fields]
        data = message.data
        point_step = int(message.point_stride)
    except (AttributeError, TypeError, ValueError) as exc:
        raise InvalidPointCloudError(f"not a foxglove.PointCloud message: {exc}") from exc
    if point_step <= 0:
        raise InvalidPointCloudError(f"point_stride must be positive, got {point_step}")
    if len(data) % point_step:
        raise InvalidPointCloudError(f"data holds {len(data)} bytes, not a multiple of point_stride {point_step}")
    fields = fields_from_codes(raw, FOXGLOVE_TYPES, "foxglove.PointCloud")
    cloud = decode_packed(data, fields, point_step, len(data) // point_step, 1, None, False, max_points)
    if message.HasField("pose"):
        cloud.points = _apply_foxglove_pose(message.pose, cloud.points)
    return cloud


def _apply_foxglove_pose(pose: Any, points: NDArray[np.float64]) -> NDArray[np.float64]:
    from perception.rosmsg import quaternion_to_rotation

    q = pose.orientation
    if (q.x, q.y, q.z, q.w) == (0.0, 0.0, 0.0, 0.0):
        rotation = np.eye(3)  # unset orientation in proto3 reads as all zeros: treat as identity
    else:
        try:
            rotation = quaternion_to_rotation(q.x, q.y, q.z, q.w)
        except ValueError as exc:
            raise InvalidPointCloudError(f"foxglove.PointCloud pose: {exc}") from exc
    t = np.array([pose.position.x, pose.position.y, pose.position.z])
    if np.allclose(rotation, np.eye(3)) and not t.any():
        return points
    out: NDArray[np.float64] = points @ rotation.T + t
    return out


def drop_bad_points(cloud: DecodedCloud, max_abs_coordinate_m: float) -> tuple[DecodedCloud, int]:
    """The cloud without points whose x/y/z is NaN, infinite or beyond ``max_abs_coordinate_m``, and how many
    were dropped (drivers mark missing returns with NaN; corrupt files produce 1e38)."""
    if cloud.points.size == 0:
        return cloud, 0
    # Fast path first: min and max propagate NaN, so two passes without temporaries clear a clean cloud.
    low, high = float(cloud.points.min()), float(cloud.points.max())
    if -max_abs_coordinate_m <= low and high <= max_abs_coordinate_m:
        return cloud, 0
    with np.errstate(invalid="ignore"):
        keep = np.all(np.abs(cloud.points) <= max_abs_coordinate_m, axis=1)  # False for NaN too
    dropped = int(keep.size - np.count_nonzero(keep))
    if not dropped:
        return cloud, 0
    kept = DecodedCloud(
        points=cloud.points[keep],
        intensity=None if cloud.intensity is None else cloud.intensity[keep],
        labels=None if cloud.labels is None else cloud.labels[keep],
        times=None if cloud.times is None else cloud.times[keep],
        stamp_ns=cloud.stamp_ns,
    )
    return kept, dropped


def _first(names: dict[str, FieldSpec], candidates: Sequence[str]) -> str | None:
    lowered = {name.lower(): name for name in names}
    for candidate in candidates:
        if candidate in lowered:
            return lowered[candidate]
    return None


def _wanted_names(names: dict[str, FieldSpec]) -> list[str]:
    wanted = ["x", "y", "z"]
    for role in (INTENSITY_NAMES, LABEL_NAMES, TIME_NAMES):
        name = _first(names, role)
        if name is not None:
            wanted.append(name)
    return wanted
