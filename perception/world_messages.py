"""BEV rasters, ego poses and clouds as the messages robotics tools display: ``foxglove.Grid``,
``foxglove.FrameTransform`` and ``foxglove.PointCloud`` (protobuf objects from ``foxglove-schemas-protobuf``),
``nav_msgs/msg/OccupancyGrid`` and ``tf2_msgs/msg/TFMessage`` (dicts for ``mcap_ros2``'s serialiser, with their
``ros2msg`` definitions). Pure: no files, no writers.

Both grid messages place cell (column i, row j) at ``origin + (i, j) * cell`` in the grid's own frame and store
row-major data, row j along the frame's y axis. Our raster has row 0 ahead and column 0 to the left
(``perception.grid``), so :func:`map_layout` flips and transposes it: the grid's x axis is the ego's forward
direction, its y axis the ego's left, and the grid pose is the ego pose moved back and right by half the extent.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.Vector2_pb2 import Vector2
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from numpy.typing import NDArray

from perception.grid import GridSpec
from perception.rosmsg import rotation_to_quaternion

WORLD_FRAME = "world"
BASE_FRAME = "base_link"
UNSEEN_OCCUPANCY = -1  # nav_msgs/OccupancyGrid's "unknown"

OCCUPANCY_GRID = "nav_msgs/msg/OccupancyGrid"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
_SEP = "=" * 80 + "\n"
_HEADER = ("std_msgs/Header", "builtin_interfaces/Time stamp\nstring frame_id\n")
_TIME = ("builtin_interfaces/Time", "int32 sec\nuint32 nanosec\n")
_QUATERNION = ("geometry_msgs/Quaternion", "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n")


def _with_deps(body: str, deps: tuple[tuple[str, str], ...]) -> str:
    return body + "".join(f"{_SEP}MSG: {name}\n{text}" for name, text in deps)


# The message definitions as ROS 2 (Humble and later) ships them, dependencies in the ``MSG:`` block format.
OCCUPANCY_GRID_DEF = _with_deps(
    "std_msgs/Header header\nnav_msgs/MapMetaData info\nint8[] data\n",
    (
        _HEADER,
        _TIME,
        (
            "nav_msgs/MapMetaData",
            "builtin_interfaces/Time map_load_time\nfloat32 resolution\nuint32 width\nuint32 height\n"
            "geometry_msgs/Pose origin\n",
        ),
        ("geometry_msgs/Pose", "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n"),
        ("geometry_msgs/Point", "float64 x\nfloat64 y\nfloat64 z\n"),
        _QUATERNION,
    ),
)
TF_MESSAGE_DEF = _with_deps(
    "geometry_msgs/TransformStamped[] transforms\n",
    (
        (
            "geometry_msgs/TransformStamped",
            "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform\n",
        ),
        _HEADER,
        _TIME,
        ("geometry_msgs/Transform", "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n"),
        ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n"),
        _QUATERNION,
    ),
)


@dataclass(frozen=True)
class GridPlacement:
    """Where a state's grid lies in the world frame: the pose of its corner cell's outer corner, and its cells."""

    x: float
    y: float
    yaw: float
    cell_m: float
    size: int


def grid_placement(pose_xy_yaw: tuple[float, float, float], grid: GridSpec) -> GridPlacement:
    """The placement of a state's grid centred on the ego pose (x, y, yaw) in the world frame."""
    px, py, yaw = (float(v) for v in pose_xy_yaw)
    half = grid.extent_m / 2
    c, s = np.cos(yaw), np.sin(yaw)
    # The corner at ego (-half, -half): behind and to the right of the ego.
    return GridPlacement(px + c * -half - s * -half, py + s * -half + c * -half, yaw, grid.cell_m, grid.size)


def map_layout(raster: NDArray[Any]) -> NDArray[Any]:
    """A (H, W) raster (row 0 ahead, column 0 left) as grid-message rows (row j along ego y, column i along ego x)."""
    return np.ascontiguousarray(raster[::-1, ::-1].T)


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw`` about z."""
    return 0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2))


def _timestamp(ns: int) -> Timestamp:
    stamp = Timestamp()
    stamp.FromNanoseconds(int(ns))
    return stamp


def frame_transform(ns: int, pose_xy_yaw: tuple[float, float, float]) -> FrameTransform:
    """The ego pose as ``world`` → ``base_link`` (planar: z 0, the grids' plane)."""
    x, y, yaw = (float(v) for v in pose_xy_yaw)
    qx, qy, qz, qw = yaw_quaternion(yaw)
    return FrameTransform(
        timestamp=_timestamp(ns),
        parent_frame_id=WORLD_FRAME,
        child_frame_id=BASE_FRAME,
        translation=Vector3(x=x, y=y, z=0.0),
        rotation=Quaternion(x=qx, y=qy, z=qz, w=qw),
    )


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": int(ns) // 1_000_000_000, "nanosec": int(ns) % 1_000_000_000}


def tf_message(ns: int, pose_xy_yaw: tuple[float, float, float]) -> dict[str, Any]:
    """The ego pose as a ``tf2_msgs/msg/TFMessage`` (dict for ``mcap_ros2``): world → base_link, for ROS tools."""
    x, y, yaw = (float(v) for v in pose_xy_yaw)
    qx, qy, qz, qw = yaw_quaternion(yaw)
    transform = {
        "header": {"stamp": _stamp(ns), "frame_id": WORLD_FRAME},
        "child_frame_id": BASE_FRAME,
        "transform": {"translation": {"x": x, "y": y, "z": 0.0}, "rotation": {"x": qx, "y": qy, "z": qz, "w": qw}},
    }
    return {"transforms": [transform]}


def _pose(placement: GridPlacement) -> Pose:
    qx, qy, qz, qw = yaw_quaternion(placement.yaw)
    return Pose(position=Vector3(x=placement.x, y=placement.y, z=0.0), orientation=Quaternion(x=qx, y=qy, z=qz, w=qw))


def foxglove_grid(ns: int, placement: GridPlacement, fields: dict[str, NDArray[np.floating]]) -> Grid:
    """A ``foxglove.Grid`` in the world frame with one float32 field per raster (each (H, W), our layout)."""
    names = list(fields)
    cells = np.stack([map_layout(np.asarray(fields[n], np.float32)) for n in names], axis=-1).astype("<f4")
    cell_stride = 4 * len(names)
    return Grid(
        timestamp=_timestamp(ns),
        frame_id=WORLD_FRAME,
        pose=_pose(placement),
        column_count=placement.size,
        cell_size=Vector2(x=placement.cell_m, y=placement.cell_m),
        row_stride=cell_stride * placement.size,
        cell_stride=cell_stride,
        fields=[
            PackedElementField(name=n, offset=4 * k, type=PackedElementField.NumericType.FLOAT32)
            for k, n in enumerate(names)
        ],
        data=cells.tobytes(),
    )


def occupancy_values(road: NDArray[np.floating], observed: NDArray[np.floating] | None = None) -> NDArray[np.int8]:
    """Road probability as OccupancyGrid values 0–100 (our layout kept), −1 where ``observed`` is below 0.5."""
    values = np.clip(np.rint(np.asarray(road, np.float64) * 100.0), 0, 100).astype(np.int8)
    if observed is not None:
        values[np.asarray(observed) < 0.5] = UNSEEN_OCCUPANCY
    return values


def occupancy_grid(ns: int, placement: GridPlacement, values: NDArray[np.int8]) -> dict[str, Any]:
    """A ``nav_msgs/msg/OccupancyGrid`` (dict for ``mcap_ros2``) of (H, W) values in our raster layout."""
    qx, qy, qz, qw = yaw_quaternion(placement.yaw)
    stamp = _stamp(ns)
    return {
        "header": {"stamp": stamp, "frame_id": WORLD_FRAME},
        "info": {
            "map_load_time": stamp,
            "resolution": float(placement.cell_m),
            "width": placement.size,
            "height": placement.size,
            "origin": {
                "position": {"x": placement.x, "y": placement.y, "z": 0.0},
                "orientation": {"x": qx, "y": qy, "z": qz, "w": qw},
            },
        },
        "data": map_layout(np.asarray(values, np.int8)).ravel().tolist(),
    }


def foxglove_point_cloud(
    ns: int, pose: NDArray[np.float64], points: NDArray[np.floating], intensity: NDArray[np.floating] | None
) -> PointCloud:
    """A vehicle-frame cloud as a ``foxglove.PointCloud`` in the world frame, placed by its own (4x4) pose: x, y, z
    and intensity as little-endian float32 per point. The pose travels in the message, so the cloud lands where
    odometry put it whichever transform a viewer holds at that time (states, and so ``/pwm/tf``, come less often)."""
    xyz = np.asarray(points, np.float32).reshape(-1, 3)
    value = np.zeros(len(xyz), np.float32) if intensity is None else np.asarray(intensity, np.float32).reshape(-1)
    packed = np.column_stack([xyz, value]).astype("<f4")
    qx, qy, qz, qw = rotation_to_quaternion(np.asarray(pose, np.float64)[:3, :3])
    t = np.asarray(pose, np.float64)[:3, 3]
    return PointCloud(
        timestamp=_timestamp(ns),
        frame_id=WORLD_FRAME,
        pose=Pose(
            position=Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
            orientation=Quaternion(x=qx, y=qy, z=qz, w=qw),
        ),
        point_stride=16,
        fields=[
            PackedElementField(name=n, offset=4 * k, type=PackedElementField.NumericType.FLOAT32)
            for k, n in enumerate(("x", "y", "z", "intensity"))
        ],
        data=packed.tobytes(),
    )
