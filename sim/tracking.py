"""Check that scan matching can track a simulated log: run KISS-ICP over its clouds and compare the end of the
estimated trajectory with the ground truth, both expressed in the first sensor frame.

A simulator whose scenes are degenerate for ICP (a plane between parallel walls) would drift here; the tests and
the benchmark hold the end error under a share of the path length.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from numpy.typing import NDArray

from sim.errors import SimError

POINTS_TOPIC = "/lidar/points"
ODOM_TOPIC = "/odom/ground_truth"


@dataclass
class TrackingResult:
    frames: int
    path_length_m: float
    end_error_m: float
    seconds: float

    @property
    def end_error_fraction(self) -> float:
        return self.end_error_m / max(self.path_length_m, 1e-9)


def _pose_matrix(msg: object) -> NDArray[np.float64]:
    p = msg.pose.pose.position  # type: ignore[attr-defined]
    q = msg.pose.pose.orientation  # type: ignore[attr-defined]
    x, y, z, w = q.x, q.y, q.z, q.w
    rot = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rot, (p.x, p.y, p.z)
    return out


def iter_scans(path: str | os.PathLike[str]) -> Iterator[tuple[int, NDArray[np.float64], NDArray[np.float64]]]:
    """(timestamp ns, points (N, 3) float64 in the sensor frame, true sensor pose 4x4) for every scan."""
    poses: dict[int, NDArray[np.float64]] = {}
    with open(path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages(topics=[POINTS_TOPIC, ODOM_TOPIC]):
            if channel.topic == ODOM_TOPIC:
                poses[message.log_time] = _pose_matrix(decoded)
                continue
            raw = np.frombuffer(decoded.data, dtype=np.float32).reshape(-1, decoded.point_step // 4)
            if message.log_time not in poses:
                raise SimError(f"scan at {message.log_time} ns has no ground-truth pose")
            yield message.log_time, raw[:, :3].astype(np.float64), poses[message.log_time]


def track_log(path: str | os.PathLike[str], max_range_m: float = 100.0, voxel_size_m: float = 1.0) -> TrackingResult:
    """Run KISS-ICP (single-threaded, no deskew: simulated scans are taken from one pose) over a log."""
    from kiss_icp.config.parser import load_config
    from kiss_icp.kiss_icp import KissICP

    config = load_config(None)
    config.data.max_range = max_range_m
    config.data.min_range = 2.0
    config.data.deskew = False
    config.mapping.voxel_size = voxel_size_m
    config.registration.max_num_threads = 1
    odometry = KissICP(config)
    started = time.perf_counter()
    first: NDArray[np.float64] | None = None
    last_true = np.eye(4)
    positions: list[NDArray[np.float64]] = []
    frames = 0
    for _, points, true_pose in iter_scans(path):
        odometry.register_frame(points, np.zeros(len(points)))
        if first is None:
            first = np.asarray(np.linalg.inv(true_pose), dtype=np.float64)
        last_true = first @ true_pose
        positions.append(last_true[:3, 3])
        frames += 1
    if frames < 2:
        raise SimError(f"{path} has fewer than two scans to track")
    estimate = np.asarray(odometry.last_pose)
    steps = np.linalg.norm(np.diff(np.array(positions), axis=0), axis=1)
    return TrackingResult(
        frames=frames,
        path_length_m=float(steps.sum()),
        end_error_m=float(np.linalg.norm(estimate[:3, 3] - last_true[:3, 3])),
        seconds=time.perf_counter() - started,
    )
