"""Pose sources: KISS-ICP tracks the synthetic street, divergence raises and resets, log poses pass through."""

from __future__ import annotations

import numpy as np
import pytest

from perception.odometry import KissIcpOdometry, LogOdometry, OdometryFailure, make_odometry, pose_xy_yaw
from perception.reader import Frame
from tests.perception.test_ingest import Scene


def _frames(n: int, step_m: float = 1.0) -> tuple[list[Frame], list[np.ndarray]]:
    scene = Scene(seed=3, length_m=n * step_m)
    poses = [scene.pose(i * step_m) for i in range(n)]
    frames = []
    for i, pose in enumerate(poses):
        c = scene.scan(pose, labels=False)
        pts = np.stack([c["x"], c["y"], c["z"]], axis=1).astype(np.float64)
        frames.append(Frame(i, i * 100_000_000, pts, c["intensity"], None, pose))
    return frames, poses


def test_kiss_icp_follows_the_true_motion() -> None:
    frames, poses = _frames(15)
    odometry = KissIcpOdometry(max_range_m=50.0, max_threads=1)
    estimated = [odometry.pose(f) for f in frames]
    # KISS-ICP starts at identity in the first sensor frame: compare motion relative to the first pose.
    truth = [np.linalg.inv(poses[0]) @ p for p in poses]
    errors = [np.linalg.norm(e[:3, 3] - t[:3, 3]) for e, t in zip(estimated, truth, strict=True)]
    assert max(errors) < 0.3
    assert pose_xy_yaw(estimated[-1])[2] == pytest.approx(pose_xy_yaw(truth[-1])[2], abs=0.02)


def test_divergence_raises_and_reset_continues_from_last_good_pose() -> None:
    frames, _ = _frames(4)
    odometry = KissIcpOdometry(
        max_range_m=50.0,
        max_threads=1,
    )
    odometry.max_step_m = 0.5  # every real 1 m step now counts as a jump
    first = odometry.pose(frames[0])
    with pytest.raises(OdometryFailure, match="jumped"):
        odometry.pose(frames[1])
    odometry.reset()
    assert odometry.resets == 1
    again = odometry.pose(frames[2])  # a new track, anchored where the last good pose was
    assert np.allclose(again, first)


def test_log_poses_and_missing_pose() -> None:
    frames, poses = _frames(2)
    odometry = make_odometry("log")
    assert isinstance(odometry, LogOdometry)
    assert np.array_equal(odometry.pose(frames[1]), poses[1])
    with pytest.raises(OdometryFailure, match="no pose"):
        odometry.pose(Frame(5, 0, frames[0].points, None, None, None))
    with pytest.raises(ValueError, match="unknown odometry"):
        make_odometry("gps")  # type: ignore[arg-type]
