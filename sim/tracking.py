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
    for stamp, points, _, pose in iter_timed_scans(path):
        yield stamp, points, pose


def iter_timed_scans(
    path: str | os.PathLike[str],
) -> Iterator[tuple[int, NDArray[np.float64], NDArray[np.float64] | None, NDArray[np.float64]]]:
    """As ``iter_scans``, with each point's time (s since the sweep start) when the cloud has a ``t`` field."""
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
            t_field = next((f for f in decoded.fields if f.name == "t"), None)
            times = None if t_field is None else raw[:, t_field.offset // 4].astype(np.float64)
            yield message.log_time, raw[:, :3].astype(np.float64), times, poses[message.log_time]


def track_log(
    path: str | os.PathLike[str],
    max_range_m: float = 100.0,
    voxel_size_m: float = 1.0,
    deskew: bool = False,
    anchor_frame: int = 0,
) -> TrackingResult:
    """Run KISS-ICP (single-threaded) over a log and compare its motion from ``anchor_frame`` to the last frame
    with the true motion, in the anchor's sensor frame.

    ``deskew`` passes the clouds' per-point times (rolling-shutter logs) to KISS-ICP's motion compensation, which
    moves each sweep to its end: estimate k is then compared with the true pose at the sweep's end, the start of
    scan k + 1. Its first sweeps are not compensated (no motion known yet) and anchor the map half a sweep off, so
    rolling-shutter comparisons anchor at a later frame, for both variants alike.
    """
    from kiss_icp.config.parser import load_config
    from kiss_icp.kiss_icp import KissICP

    config = load_config(None)
    config.data.max_range = max_range_m
    config.data.min_range = 2.0
    config.data.deskew = deskew
    config.mapping.voxel_size = voxel_size_m
    config.registration.max_num_threads = 1
    odometry = KissICP(config)
    started = time.perf_counter()
    truth: list[NDArray[np.float64]] = []
    estimates: list[NDArray[np.float64]] = []
    for _, points, times, true_pose in iter_timed_scans(path):
        stamps = times if deskew and times is not None else np.zeros(0)
        odometry.register_frame(points, stamps)
        truth.append(true_pose)
        estimates.append(np.array(odometry.last_pose, dtype=np.float64))
    frames = len(truth)
    shift = 1 if deskew else 0  # which true pose an estimate is the pose of
    if frames < anchor_frame + shift + 2:
        raise SimError(f"{path} has too few scans ({frames}) to track from frame {anchor_frame}")
    last = frames - 1 - shift
    true_motion = np.linalg.inv(truth[anchor_frame + shift]) @ truth[last + shift]
    estimated_motion = np.linalg.inv(estimates[anchor_frame]) @ estimates[last]
    positions = np.array([pose[:3, 3] for pose in truth])
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    return TrackingResult(
        frames=frames,
        path_length_m=float(steps[anchor_frame + shift : last + shift].sum()),
        end_error_m=float(np.linalg.norm(estimated_motion[:3, 3] - true_motion[:3, 3])),
        seconds=time.perf_counter() - started,
    )
