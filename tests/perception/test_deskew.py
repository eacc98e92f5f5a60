"""Per-point times: found under their driver names, converted to seconds whatever the unit, and given to KISS-ICP's
deskew, which tracks a rolling-shutter simulated drive better than reading each sweep as one rigid cloud."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from perception.errors import InvalidPointCloudError
from perception.odometry import KissIcpOdometry
from perception.pointfields import FieldSpec, decode_packed, sweep_times_s
from perception.reader import open_log
from sim.log import SimConfig, simulate_log
from sim.tracking import track_log

F32 = np.dtype(np.float32)


def _cloud(time_name: str | None, time_dtype: str, times: np.ndarray) -> bytes:
    names = ["x", "y", "z"] + ([time_name] if time_name else [])
    formats = ["<f4"] * 3 + ([time_dtype] if time_name else [])
    packed = np.zeros(len(times), dtype=np.dtype({"names": names, "formats": formats}))
    packed["x"] = np.arange(len(times), dtype=np.float32)
    if time_name:
        packed[time_name] = times
    return packed.tobytes()


def _fields(time_name: str | None, time_dtype: str) -> tuple[list[FieldSpec], int]:
    specs = [FieldSpec("x", 0, F32), FieldSpec("y", 4, F32), FieldSpec("z", 8, F32)]
    if time_name:
        specs.append(FieldSpec(time_name, 12, np.dtype(time_dtype)))
    return specs, 12 + (np.dtype(time_dtype).itemsize if time_name else 0)


@pytest.mark.parametrize(
    ("name", "dtype", "stored"),
    [
        ("t", "<f4", np.array([0.0, 0.025, 0.05, 0.1])),  # Velodyne-style: float32 s since the sweep start
        ("t", "<u4", np.array([0, 25_000_000, 50_000_000, 100_000_000])),  # Ouster: uint32 ns since the start
        ("timestamp", "<f8", 1_700_000_000.5 + np.array([0.0, 0.025, 0.05, 0.1])),  # Hesai: absolute float s
        ("timestamp", "<u8", 1_700_000_000_500_000_000 + np.array([0, 25_000_000, 50_000_000, 100_000_000])),
        ("time", "<f8", np.array([0.0, 25_000_000.0, 50_000_000.0, 100_000_000.0])),  # float ns
        ("time", "<u4", np.array([0, 25_000, 50_000, 100_000])),  # integer microseconds
    ],
)
def test_time_fields_are_found_and_converted_to_seconds(name: str, dtype: str, stored: np.ndarray) -> None:
    fields, step = _fields(name, dtype)
    cloud = decode_packed(_cloud(name, dtype, stored.astype(dtype)), fields, step, len(stored))
    assert cloud.times is not None
    np.testing.assert_allclose(cloud.times, [0.0, 0.025, 0.05, 0.1], atol=2e-6)


def test_no_time_field_or_one_time_for_all_points_means_no_times() -> None:
    fields, step = _fields(None, "<f4")
    assert decode_packed(_cloud(None, "<f4", np.zeros(4)), fields, step, 4).times is None
    fields, step = _fields("t", "<u4")
    assert decode_packed(_cloud("t", "<u4", np.full(4, 7)), fields, step, 4).times is None


def test_absurd_times_are_refused() -> None:
    with pytest.raises(InvalidPointCloudError, match="spans"):
        sweep_times_s(np.array([0, 10**12], dtype=np.uint64), "t")  # 1000 s even as nanoseconds
    with pytest.raises(InvalidPointCloudError, match="NaN"):
        sweep_times_s(np.array([0.0, np.nan], dtype=np.float32), "time")


def _yaw(pose: np.ndarray) -> float:
    return float(np.arctan2(pose[1, 0], pose[0, 0]))


def _true_end_frame(points: np.ndarray, times: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """Each point (in the sensor frame of its firing time) in the sensor frame at the sweep end, through the true
    poses at the sweep's start and end (the next scan's stamp), interpolated in position and yaw."""
    share = times / (times.max() + 1e-12)
    dyaw = np.angle(np.exp(1j * (_yaw(end) - _yaw(start))))
    angle = share * dyaw
    c, s = np.cos(angle), np.sin(angle)
    rot_z = np.zeros((len(share), 3, 3))
    rot_z[:, 0, 0], rot_z[:, 0, 1], rot_z[:, 1, 0], rot_z[:, 1, 1], rot_z[:, 2, 2] = c, -s, s, c, 1.0
    rotations = rot_z @ start[:3, :3]
    positions = start[:3, 3] + share[:, None] * (end[:3, 3] - start[:3, 3])
    world = np.einsum("nij,nj->ni", rotations, points) + positions
    out: np.ndarray = (world - end[:3, 3]) @ end[:3, :3]
    return out


@pytest.fixture(scope="module")
def rolling_drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rolling") / "drive.mcap"
    config = SimConfig(
        seed=3, world="suburban", duration_s=4.0, beams=16, columns=1024, size_m=400.0, rolling_shutter=True
    )
    simulate_log(path, config)
    return path


def test_deskew_undoes_the_rolling_shutter_smear(rolling_drive: Path) -> None:
    """KISS-ICP fed the per-point times moves each sweep's points to where the sensor was at the sweep end: they
    land near the true end-of-sweep geometry, where the raw points lie up to a sweep's motion off."""
    odometry = KissIcpOdometry(max_range_m=100.0, min_range_m=2.0, voxel_size_m=1.0, deskew=True, max_threads=1)
    with open_log(rolling_drive) as reader:
        frames = list(reader)
    raw_errors, deskewed_errors = [], []
    for frame, following in zip(frames, frames[1:], strict=False):
        assert frame.point_times is not None and frame.gt_pose is not None and following.gt_pose is not None
        assert 0.09 < float(frame.point_times.max()) <= 0.1  # float32 seconds since the sweep start, 10 Hz
        odometry.pose(frame)
        compensated = odometry.compensated(frame)
        assert compensated.shape == frame.points.shape
        if frame.index < 3:
            continue  # KISS-ICP deskews with its last frame-to-frame motion: none yet on the first sweeps
        truth = _true_end_frame(frame.points, frame.point_times, frame.gt_pose, following.gt_pose)
        raw_errors.append(np.median(np.linalg.norm(frame.points - truth, axis=1)))
        deskewed_errors.append(np.median(np.linalg.norm(compensated - truth, axis=1)))
    raw, deskewed = float(np.median(raw_errors)), float(np.median(deskewed_errors))
    assert raw > 0.3, raw  # the smear is there: half a sweep's motion at 5-15 m/s
    assert deskewed <= 0.2 * raw, (deskewed, raw)


def test_deskew_off_leaves_the_points_as_read(rolling_drive: Path) -> None:
    odometry = KissIcpOdometry(max_range_m=100.0, min_range_m=2.0, voxel_size_m=1.0, deskew=False, max_threads=1)
    with open_log(rolling_drive) as reader:
        for frame in list(reader)[:3]:
            odometry.pose(frame)
            assert odometry.compensated(frame) is frame.points


def test_rolling_shutter_is_off_by_default_and_changes_nothing_then(tmp_path: Path) -> None:
    config = SimConfig(seed=3, world="grid", duration_s=0.3, beams=8, columns=512, size_m=300.0, moving_cars=0)
    assert not config.rolling_shutter
    simulate_log(tmp_path / "plain.mcap", config)
    with open_log(tmp_path / "plain.mcap") as reader:
        assert all(frame.point_times is None for frame in reader)


def test_a_deskewed_rolling_shutter_drive_stays_on_track(rolling_drive: Path) -> None:
    result = track_log(rolling_drive, deskew=True, anchor_frame=2)
    assert result.path_length_m > 20
    assert result.end_error_fraction < 0.015, result
