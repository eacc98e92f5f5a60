"""The ROS 2 messages the simulator writes (``sensor_msgs/msg/PointCloud2``, ``nav_msgs/msg/Odometry``): their
``ros2msg`` definitions with dependencies appended in the ``MSG:`` block format, and dict builders for
``mcap_ros2``. Kept inside ``sim`` so the simulator stays an independent writer that the perception reader is
tested against.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
FLOAT32, FLOAT64, UINT32 = 7, 8, 6  # sensor_msgs/PointField datatype codes

_SEP = "=" * 80 + "\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_TIME = "int32 sec\nuint32 nanosec\n"


def _with_deps(body: str, deps: list[tuple[str, str]]) -> str:
    return body + "".join(f"{_SEP}MSG: {name}\n{text}" for name, text in deps)


POINTCLOUD2_DEF = _with_deps(
    "std_msgs/Header header\nuint32 height\nuint32 width\nsensor_msgs/PointField[] fields\nbool is_bigendian\n"
    "uint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n",
    [
        ("std_msgs/Header", _HEADER),
        ("builtin_interfaces/Time", _TIME),
        (
            "sensor_msgs/PointField",
            "uint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\nuint8 INT32=5\nuint8 UINT32=6\n"
            "uint8 FLOAT32=7\nuint8 FLOAT64=8\nstring name\nuint32 offset\nuint8 datatype\nuint32 count\n",
        ),
    ],
)

ODOMETRY_DEF = _with_deps(
    "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
    "geometry_msgs/TwistWithCovariance twist\n",
    [
        ("std_msgs/Header", _HEADER),
        ("builtin_interfaces/Time", _TIME),
        ("geometry_msgs/PoseWithCovariance", "geometry_msgs/Pose pose\nfloat64[36] covariance\n"),
        ("geometry_msgs/Pose", "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n"),
        ("geometry_msgs/Point", "float64 x\nfloat64 y\nfloat64 z\n"),
        ("geometry_msgs/Quaternion", "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"),
        ("geometry_msgs/TwistWithCovariance", "geometry_msgs/Twist twist\nfloat64[36] covariance\n"),
        ("geometry_msgs/Twist", "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n"),
        ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n"),
    ],
)

# x, y, z, intensity as float32 then the SemanticKITTI label as uint32: 20 bytes per point, no padding.
POINT_DTYPE = np.dtype(
    {
        "names": ["x", "y", "z", "intensity", "label"],
        "formats": ["<f4", "<f4", "<f4", "<f4", "<u4"],
        "offsets": [0, 4, 8, 12, 16],
        "itemsize": 20,
    }
)


def pointcloud2_fields(dtype: np.dtype[Any]) -> list[dict[str, Any]]:
    """The sensor_msgs/PointField list that describes points of ``dtype`` (float32, float64 or uint32 fields)."""
    layout: Mapping[str, Any] = dtype.fields or {}
    codes = {np.dtype("<f4"): FLOAT32, np.dtype("<f8"): FLOAT64, np.dtype("<u4"): UINT32}
    return [
        {"name": name, "offset": layout[name][1], "datatype": codes[layout[name][0]], "count": 1}
        for name in dtype.names or ()
    ]


POINT_FIELDS = pointcloud2_fields(POINT_DTYPE)


def stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


# The same without the label: what a real, unlabelled drive carries (16 bytes per point).
UNLABELLED_DTYPE = np.dtype(
    {"names": ["x", "y", "z", "intensity"], "formats": ["<f4"] * 4, "offsets": [0, 4, 8, 12], "itemsize": 16}
)


def _with_time(base: np.dtype[Any]) -> np.dtype[Any]:
    """``base`` with a float32 ``t`` appended after its last field."""
    names = list(base.names or ())
    layout: Mapping[str, Any] = base.fields or {}
    spec: dict[str, Any] = {
        "names": [*names, "t"],
        "formats": [*(layout[n][0] for n in names), "<f4"],
        "offsets": [*(layout[n][1] for n in names), base.itemsize],
        "itemsize": base.itemsize + 4,
    }
    return np.dtype(spec)  # type: ignore[call-overload]


def pointcloud2(
    ns: int,
    frame_id: str,
    xyz: NDArray[np.float32],
    intensity: NDArray[np.float32],
    label: NDArray[np.uint32] | None,
    times: NDArray[np.float32] | None = None,
) -> dict[str, Any]:
    """An unorganised cloud (height 1) with the fields of ``POINT_DTYPE`` (no label field when ``label`` is None),
    then, when ``times`` is given, ``t``: float32 seconds since the sweep start (the Velodyne/Ouster-driver name)."""
    dtype = POINT_DTYPE if label is not None else UNLABELLED_DTYPE
    fields = POINT_FIELDS if label is not None else POINT_FIELDS[:4]
    if times is not None:
        dtype = _with_time(dtype)
        fields = [*fields, {"name": "t", "offset": dtype.itemsize - 4, "datatype": FLOAT32, "count": 1}]
    packed = np.empty(len(xyz), dtype=dtype)
    packed["x"], packed["y"], packed["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    packed["intensity"] = intensity
    if label is not None:
        packed["label"] = label
    if times is not None:
        packed["t"] = times
    return {
        "header": {"stamp": stamp(ns), "frame_id": frame_id},
        "height": 1,
        "width": len(xyz),
        "fields": fields,
        "is_bigendian": False,
        "point_step": dtype.itemsize,
        "row_step": dtype.itemsize * len(xyz),
        "data": packed.tobytes(),
        "is_dense": True,
    }


def quaternion_zyx(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> dict[str, float]:
    """The rotation Rz(yaw) Ry(pitch) Rx(roll) as a unit quaternion (x, y, z, w)."""
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    return {
        "x": float(sr * cp * cy - cr * sp * sy),
        "y": float(cr * sp * cy + sr * cp * sy),
        "z": float(cr * cp * sy - sr * sp * cy),
        "w": float(cr * cp * cy + sr * sp * sy),
    }


def odometry(
    ns: int,
    frame_id: str,
    child_frame_id: str,
    xyz: tuple[float, float, float],
    yaw: float,
    velocity: tuple[float, float, float],
    yaw_rate: float,
    pitch: float = 0.0,
    roll: float = 0.0,
) -> dict[str, Any]:
    """The sensor pose (attitude Rz(yaw) Ry(pitch) Rx(roll)); twist in the child frame."""
    zero36 = [0.0] * 36
    return {
        "header": {"stamp": stamp(ns), "frame_id": frame_id},
        "child_frame_id": child_frame_id,
        "pose": {
            "pose": {
                "position": {"x": xyz[0], "y": xyz[1], "z": xyz[2]},
                "orientation": quaternion_zyx(yaw, pitch, roll),
            },
            "covariance": zero36,
        },
        "twist": {
            "twist": {
                "linear": {"x": velocity[0], "y": velocity[1], "z": velocity[2]},
                "angular": {"x": 0.0, "y": 0.0, "z": yaw_rate},
            },
            "covariance": zero36,
        },
    }
