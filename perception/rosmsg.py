"""ROS 2 message definitions (``ros2msg`` text) for the messages pwm writes and reads: ``sensor_msgs/msg/PointCloud2``
and ``nav_msgs/msg/Odometry``, plus builders that turn numpy arrays into the dicts ``mcap_ros2`` serialises.

The definitions follow the ROS 2 Humble interfaces with their dependencies appended in the ``MSG:`` block format
that ``rosbag2`` and ``mcap_ros2`` use.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"

_SEPARATOR = "=" * 80 + "\n"

_HEADER = """builtin_interfaces/Time stamp
string frame_id
"""
_TIME = """int32 sec
uint32 nanosec
"""
_POINT_FIELD = """uint8 INT8    = 1
uint8 UINT8   = 2
uint8 INT16   = 3
uint8 UINT16  = 4
uint8 INT32   = 5
uint8 UINT32  = 6
uint8 FLOAT32 = 7
uint8 FLOAT64 = 8
string name
uint32 offset
uint8  datatype
uint32 count
"""


def _block(name: str, text: str) -> str:
    return f"{_SEPARATOR}MSG: {name}\n{text}"


POINTCLOUD2_MSGDEF = (
    """std_msgs/Header header
uint32 height
uint32 width
sensor_msgs/PointField[] fields
bool    is_bigendian
uint32  point_step
uint32  row_step
uint8[] data
bool is_dense
"""
    + _block("std_msgs/Header", _HEADER)
    + _block("builtin_interfaces/Time", _TIME)
    + _block("sensor_msgs/PointField", _POINT_FIELD)
)

ODOMETRY_MSGDEF = (
    """std_msgs/Header header
string child_frame_id
geometry_msgs/PoseWithCovariance pose
geometry_msgs/TwistWithCovariance twist
"""
    + _block("std_msgs/Header", _HEADER)
    + _block("builtin_interfaces/Time", _TIME)
    + _block("geometry_msgs/PoseWithCovariance", "geometry_msgs/Pose pose\nfloat64[36] covariance\n")
    + _block("geometry_msgs/Pose", "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n")
    + _block("geometry_msgs/Point", "float64 x\nfloat64 y\nfloat64 z\n")
    + _block("geometry_msgs/Quaternion", "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n")
    + _block("geometry_msgs/TwistWithCovariance", "geometry_msgs/Twist twist\nfloat64[36] covariance\n")
    + _block("geometry_msgs/Twist", "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n")
    + _block("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n")
)

# ROS sensor_msgs/PointField datatype codes by numpy dtype (Foxglove's codes differ: see ``pointfields``).
ROS_DATATYPE = {
    np.dtype(np.int8): 1,
    np.dtype(np.uint8): 2,
    np.dtype(np.int16): 3,
    np.dtype(np.uint16): 4,
    np.dtype(np.int32): 5,
    np.dtype(np.uint32): 6,
    np.dtype(np.float32): 7,
    np.dtype(np.float64): 8,
}


def stamp(timestamp_ns: int) -> dict[str, int]:
    """A ``builtin_interfaces/Time`` dict."""
    return {"sec": int(timestamp_ns // 1_000_000_000), "nanosec": int(timestamp_ns % 1_000_000_000)}


def pointcloud2_message(columns: dict[str, NDArray[Any]], timestamp_ns: int, frame_id: str = "lidar") -> dict[str, Any]:
    """A PointCloud2 dict (one row, packed little-endian) from equally long 1-D numpy columns, in order."""
    names = list(columns)
    if not names:
        raise ValueError("a point cloud needs at least one field")
    count = len(columns[names[0]])
    dtype = np.dtype([(name, np.asarray(columns[name]).dtype.newbyteorder("<")) for name in names])
    packed = np.empty(count, dtype=dtype)
    for name in names:
        column = np.asarray(columns[name])
        if column.shape != (count,):
            raise ValueError(f"column {name!r} has shape {column.shape}, expected ({count},)")
        packed[name] = column
    fields = [
        {
            "name": name,
            "offset": dtype.fields[name][1],  # type: ignore[index]
            "datatype": ROS_DATATYPE[np.dtype(dtype.fields[name][0]).newbyteorder("=")],  # type: ignore[index]
            "count": 1,
        }
        for name in names
    ]
    return {
        "header": {"stamp": stamp(timestamp_ns), "frame_id": frame_id},
        "height": 1,
        "width": count,
        "fields": fields,
        "is_bigendian": False,
        "point_step": dtype.itemsize,
        "row_step": dtype.itemsize * count,
        "data": packed.tobytes(),
        "is_dense": True,
    }


def odometry_message(
    pose: NDArray[np.floating], timestamp_ns: int, frame_id: str = "odom", child_frame_id: str = "lidar"
) -> dict[str, Any]:
    """A nav_msgs/Odometry dict for a 4x4 pose (rotation as a unit quaternion)."""
    qx, qy, qz, qw = rotation_to_quaternion(np.asarray(pose, dtype=np.float64)[:3, :3])
    return {
        "header": {"stamp": stamp(timestamp_ns), "frame_id": frame_id},
        "child_frame_id": child_frame_id,
        "pose": {
            "pose": {
                "position": {"x": float(pose[0, 3]), "y": float(pose[1, 3]), "z": float(pose[2, 3])},
                "orientation": {"x": qx, "y": qy, "z": qz, "w": qw},
            },
            "covariance": [0.0] * 36,
        },
        "twist": {"twist": {}, "covariance": [0.0] * 36},
    }


def rotation_to_quaternion(rotation: NDArray[np.float64]) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix (Shepperd's method, numerically stable for every angle)."""
    m = rotation
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    return float(x), float(y), float(z), float(w)


def quaternion_to_rotation(x: float, y: float, z: float, w: float) -> NDArray[np.float64]:
    """Rotation matrix of a quaternion (normalised first; a zero quaternion raises ValueError)."""
    norm = float(np.sqrt(x * x + y * y + z * z + w * w))
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError("quaternion is zero or not finite")
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
