"""Frames: the tf tree (``perception.frames``) and clouds moved into the vehicle frame before odometry.

The acceptance drive is a simulated one rewritten through ``mcap_ros2``'s writer twice: once in the vehicle frame
(``base_link``), once as a lidar mounted 1.8 m up and turned 90° in yaw (points moved by the inverse mount, frame
``lidar``, one ``/tf_static`` base_link → lidar). Both must give the same samples. Points are rewritten as float64
so the round trip through the mount is exact to rounding, far below any cell or voxel boundary.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer

from cli import main
from perception.errors import TfCycleError, TransformNotFoundError
from perception.frames import TfTree, apply, invert, tf_transforms, transform
from perception.grid import GridSpec
from perception.ingest import IngestConfig, ingest_log
from perception.reader import open_log
from perception.world_messages import TF_MESSAGE, TF_MESSAGE_DEF
from replay.buffer import ReplayBuffer
from service.ingestion import ingest_into_buffer
from service.settings import load_settings
from sim import messages

try:  # a ROS 1 installation's genpy when there is one, else the copy mcap_ros1 vendors (as its decoder does)
    from genpy import Time, dynamic
except ImportError:
    from mcap_ros1._vendor.genpy import dynamic
    from mcap_ros1._vendor.genpy.rostime import Time

YAW_90 = (0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4))
MOUNT = transform((0.0, 0.0, 1.8), YAW_90)  # lidar points into base_link
REWRITTEN_DTYPE = np.dtype(
    {
        "names": ["x", "y", "z", "intensity", "label"],
        "formats": ["<f8", "<f8", "<f8", "<f4", "<u4"],
        "offsets": [0, 8, 16, 24, 28],
        "itemsize": 32,
    }
)
REWRITTEN_FIELDS = messages.pointcloud2_fields(REWRITTEN_DTYPE)


# -- the tree -----------------------------------------------------------------------------------------------------


def _points() -> np.ndarray:
    return np.random.default_rng(0).normal(size=(50, 3)) * 10


def test_a_chain_composes_parent_to_child() -> None:
    tree = TfTree()
    base_mount = transform((1.0, 0.0, 1.5), YAW_90)
    mount_lidar = transform((0.0, 0.2, 0.3), (0.0, math.sin(0.1), 0.0, math.cos(0.1)))
    tree.add("base_link", "mount", base_mount, static=True)
    tree.add("mount", "lidar", mount_lidar, static=True)
    p = _points()
    expected = apply(base_mount, apply(mount_lidar, p))
    assert np.allclose(apply(tree.lookup("base_link", "lidar"), p), expected, atol=1e-12)
    # The inverse direction, and a lookup between two branches (through their common ancestor).
    assert np.allclose(apply(tree.lookup("lidar", "base_link"), expected), p, atol=1e-12)
    imu = transform((0.5, 0.0, 0.0))
    tree.add("base_link", "imu", imu, static=True)
    assert np.allclose(apply(tree.lookup("imu", "lidar"), p), apply(invert(imu), expected), atol=1e-12)
    assert np.array_equal(tree.lookup("lidar", "lidar"), np.eye(4))


def test_a_quaternion_turns_the_way_ros_does() -> None:
    # 90° yaw: the lidar's x axis points along base_link's y.
    assert np.allclose(apply(MOUNT, np.array([[1.0, 0.0, 0.0]])), [[0.0, 1.0, 1.8]], atol=1e-12)


def test_a_missing_frame_names_both_frames() -> None:
    tree = TfTree()
    tree.add("base_link", "imu", transform((0.5, 0.0, 0.0)), static=True)
    with pytest.raises(TransformNotFoundError, match="'lidar'.*'base_link'"):
        tree.lookup("base_link", "lidar", 0)
    with pytest.raises(TransformNotFoundError, match="'lidar'.*'base_link'"):
        TfTree().lookup("base_link", "/lidar", 0)  # a ROS 1 leading slash is dropped


def test_dynamic_transforms_are_taken_at_or_before_the_time() -> None:
    tree = TfTree()
    for t_ns, z in ((100, 1.0), (200, 2.0), (300, 3.0)):
        tree.add("base_link", "lidar", transform((0.0, 0.0, z)), t_ns)
    assert tree.lookup("base_link", "lidar", 250)[2, 3] == 2.0
    assert tree.lookup("base_link", "lidar", 300)[2, 3] == 3.0
    assert tree.lookup("base_link", "lidar", 10**12)[2, 3] == 3.0
    with pytest.raises(TransformNotFoundError, match="'lidar'.*'base_link'.*later"):
        tree.lookup("base_link", "lidar", 50)


def test_a_ros1_tf_message_reads_like_a_ros2_one() -> None:
    sep = "=" * 80 + "\n"
    definition = "geometry_msgs/TransformStamped[] transforms\n" + "".join(
        f"{sep}MSG: {name}\n{text}"
        for name, text in (
            ("geometry_msgs/TransformStamped", "Header header\nstring child_frame_id\nTransform transform\n"),
            ("std_msgs/Header", "uint32 seq\ntime stamp\nstring frame_id\n"),
            ("geometry_msgs/Transform", "Vector3 translation\nQuaternion rotation\n"),
            ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n"),
            ("geometry_msgs/Quaternion", "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"),
        )
    )
    t = dynamic.generate_dynamic("tf2_msgs/TFMessage", definition)
    stamped = t["geometry_msgs/TransformStamped"](
        header=t["std_msgs/Header"](seq=0, stamp=Time(2, 5), frame_id="/base_link"),
        child_frame_id="/lidar",
        transform=t["geometry_msgs/Transform"](
            t["geometry_msgs/Vector3"](0, 0, 1.8), t["geometry_msgs/Quaternion"](*YAW_90)
        ),
    )
    ((parent, child, mount, ns),) = tf_transforms(t["tf2_msgs/TFMessage"](transforms=[stamped]))
    assert ns == 2_000_000_005 and np.allclose(mount, MOUNT, atol=1e-12)
    tree = TfTree()
    tree.add(parent, child, mount, ns, static=True)
    assert np.allclose(tree.lookup("base_link", "lidar"), MOUNT, atol=1e-12)  # the leading slashes are dropped


def test_a_cycle_is_refused() -> None:
    tree = TfTree()
    tree.add("a", "b", transform(), static=True)
    tree.add("b", "c", transform(), static=True)
    tree.add("c", "a", transform(), static=True)
    with pytest.raises(TfCycleError, match="cycle"):
        tree.lookup("base_link", "a", 0)


# -- the acceptance: a mounted lidar gives the vehicle-frame BEV -------------------------------------------------


def _rewrite(src_log: Path, out: Path, frame_id: str, mount: np.ndarray | None, tf: list[tuple[str, str]]) -> Path:
    """The drive rewritten through mcap_ros2's writer: clouds in ``frame_id`` (points moved by the inverse of
    ``mount``, base_link from lidar), odometry as recorded, and one /tf_static with the ``tf`` (parent, child)
    pairs, each the mount (``MOUNT``), written first as ``ros2 bag record`` latches it."""
    to_sensor = invert(mount) if mount is not None else np.eye(4)
    with src_log.open("rb") as src, out.open("wb") as dst:
        writer = Ros2Writer(dst)
        cloud_schema = writer.register_msgdef(messages.POINTCLOUD2, messages.POINTCLOUD2_DEF)
        odom_schema = writer.register_msgdef(messages.ODOMETRY, messages.ODOMETRY_DEF)
        if tf:
            assert mount is not None
            tf_schema = writer.register_msgdef(TF_MESSAGE, TF_MESSAGE_DEF)
            transforms = [
                {
                    "header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": parent},
                    "child_frame_id": child,
                    "transform": {
                        "translation": dict(zip("xyz", mount[:3, 3].tolist(), strict=True)),
                        "rotation": dict(zip("xyzw", YAW_90, strict=True)),
                    },
                }
                for parent, child in tf
            ]
            writer.write_message("/tf_static", tf_schema, {"transforms": transforms}, log_time=0, publish_time=0)
        reader = make_reader(src, decoder_factories=[Ros2DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert schema is not None
            if schema.name == messages.POINTCLOUD2:
                assert decoded.point_step == messages.POINT_DTYPE.itemsize
                raw = np.frombuffer(bytes(decoded.data), dtype=messages.POINT_DTYPE)
                xyz = np.stack([raw["x"], raw["y"], raw["z"]], axis=1).astype(np.float64)
                out_points = np.zeros(len(raw), dtype=REWRITTEN_DTYPE)
                moved = apply(to_sensor, xyz)
                out_points["x"], out_points["y"], out_points["z"] = moved[:, 0], moved[:, 1], moved[:, 2]
                out_points["intensity"], out_points["label"] = raw["intensity"], raw["label"]
                cloud: dict[str, Any] = {
                    "header": {"stamp": decoded.header.stamp, "frame_id": frame_id},
                    "height": 1,
                    "width": len(raw),
                    "fields": REWRITTEN_FIELDS,
                    "is_bigendian": False,
                    "point_step": REWRITTEN_DTYPE.itemsize,
                    "row_step": REWRITTEN_DTYPE.itemsize * len(raw),
                    "data": out_points.tobytes(),
                    "is_dense": True,
                }
                writer.write_message(channel.topic, cloud_schema, cloud, message.log_time, message.publish_time)
            elif schema.name == messages.ODOMETRY:
                writer.write_message(channel.topic, odom_schema, decoded, message.log_time, message.publish_time)
            else:
                raise AssertionError(f"unexpected schema {schema.name}")
        writer.finish()
    return out


@pytest.fixture(scope="module")
def drives(tmp_path_factory: pytest.TempPathFactory, grid_drive: Path) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("frames")
    sim = grid_drive
    return {
        "vehicle": _rewrite(sim, root / "vehicle.mcap", "base_link", None, []),
        "mounted": _rewrite(sim, root / "mounted.mcap", "lidar", MOUNT, [("base_link", "lidar")]),
        "unplaced": _rewrite(sim, root / "unplaced.mcap", "lidar", MOUNT, [("base_link", "imu")]),
        "no_tf": _rewrite(sim, root / "no-tf.mcap", "lidar", MOUNT, []),
    }


def test_the_mounted_lidar_log_carries_its_points_in_the_lidar_frame(drives: dict[str, Path]) -> None:
    with drives["mounted"].open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[Ros2DecoderFactory()])
        first = next(d for _, c, _, d in reader.iter_decoded_messages() if c.topic == "/lidar/points")
    assert first.header.frame_id == "lidar"
    # The points really moved: the mount's 1.8 m is in their heights.
    with open_log(drives["vehicle"]) as a, open_log(drives["no_tf"]) as b:
        za, zb = next(iter(a)).points[:, 2], next(iter(b)).points[:, 2]
    assert abs(float(np.median(za) - np.median(zb)) - 1.8) < 1e-6


def test_a_mounted_lidar_gives_the_vehicle_frame_frames_and_samples(drives: dict[str, Path]) -> None:
    with open_log(drives["vehicle"]) as a, open_log(drives["mounted"]) as b:
        frames_a, frames_b = list(a), list(b)
        assert (a.status, b.status) == ("ok", "ok")
    assert len(frames_a) == len(frames_b) >= 30
    for fa, fb in zip(frames_a, frames_b, strict=True):
        assert fa.timestamp_ns == fb.timestamp_ns
        assert np.allclose(fa.points, fb.points, rtol=0, atol=1e-9)

    # KISS-ICP localises from the clouds themselves: it sees the vehicle frame in both logs.
    config = IngestConfig(grid=GridSpec(64, 40.0), past_m=10.0, future_m=10.0, stride_m=4.0, odometry="kiss-icp")
    with ingest_log(drives["vehicle"], config) as run_a, ingest_log(drives["mounted"], config) as run_b:
        samples_a, samples_b = list(run_a), list(run_b)
    assert (run_a.report.status, run_b.report.status) == ("ok", "ok")
    assert len(samples_a) == len(samples_b) >= 1
    for sa, sb in zip(samples_a, samples_b, strict=True):
        assert sa.meta.timestamp_ns == sb.meta.timestamp_ns
        assert np.allclose(sa.meta.pose_xy_yaw, sb.meta.pose_xy_yaw, rtol=0, atol=1e-6)
        assert np.allclose(sa.x_past, sb.x_past, rtol=0, atol=1e-5)
        assert np.allclose(sa.x_full, sb.x_full, rtol=0, atol=1e-5)


def test_a_frame_tf_never_places_is_an_error_naming_both_frames(drives: dict[str, Path]) -> None:
    with open_log(drives["unplaced"]) as reader, pytest.raises(TransformNotFoundError) as caught:
        list(reader)
    assert "'lidar'" in str(caught.value) and "'base_link'" in str(caught.value)

    config = IngestConfig(grid=GridSpec(64, 40.0), past_m=10.0, future_m=10.0, odometry="log")
    with ingest_log(drives["unplaced"], config) as run:
        assert list(run) == []
    assert run.report.status == "refused" and run.report.samples == 0
    assert run.report.error is not None and "'lidar'" in run.report.error and "'base_link'" in run.report.error


def test_a_vehicle_frame_other_than_base_link_is_configurable(drives: dict[str, Path]) -> None:
    # With the lidar as the vehicle frame, the mounted log's clouds are there already: taken as recorded.
    with open_log(drives["mounted"], vehicle_frame="lidar") as reader:
        frames = list(reader)
    with open_log(drives["no_tf"]) as raw:
        assert np.allclose(frames[0].points, next(iter(raw)).points, rtol=0, atol=1e-12)
    with (
        open_log(drives["unplaced"], vehicle_frame="imu") as reader,
        pytest.raises(TransformNotFoundError, match="imu"),
    ):
        list(reader)


def test_a_log_without_any_tf_is_read_in_the_vehicle_frame(drives: dict[str, Path]) -> None:
    # No tf topic at all (the simulator's logs, older recordings): nothing to place the clouds with, so they are
    # taken as recorded, as before tf was read.
    with open_log(drives["no_tf"]) as reader:
        assert len(list(reader)) >= 30 and reader.status == "ok"


def test_cli_refuses_an_unplaced_log_with_exit_2(
    drives: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "samples"
    code = main(["--data-dir", str(tmp_path / "var"), "ingest", str(drives["unplaced"]), "--out-dir", str(out)])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("pwm ingest: error:") and "\n" not in err
    assert "'lidar'" in err and "'base_link'" in err
    assert not out.exists() or not list(out.iterdir())


def test_the_service_records_an_unplaced_log_as_refused(
    drives: dict[str, Path], sqlite_url: str, data_dir: Path
) -> None:
    settings = load_settings(
        data_dir=data_dir, database_url=sqlite_url, perception={"past_m": 10.0, "future_m": 10.0, "grid_size": 64}
    )
    with ReplayBuffer(sqlite_url, settings.blob_dir) as buffer:
        report = ingest_into_buffer(drives["unplaced"], buffer, settings)
        (record,) = buffer.logs()
        assert buffer.ids() == []
    assert report.status == record.status == "refused"
    assert record.error is not None and "'lidar'" in record.error and "'base_link'" in record.error
