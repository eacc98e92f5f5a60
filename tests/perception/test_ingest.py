"""Ingestion end to end on real MCAP logs of a synthetic drive: poses, windows, road agreement, partial logs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from perception.grid import Channel, GridSpec
from perception.ingest import IngestConfig, ingest_log
from tests.perception.mcap_fixtures import truncate_file, write_pointcloud2_log

ROAD_HALF_WIDTH_M = 4.0
CURB_M = 0.15
SENSOR_HEIGHT_M = 1.7


def centre_y(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """The road's centre line: a gentle S-bend so yaw changes along the drive."""
    return 4.0 * np.sin(x / 25.0)


def is_road(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.bool_]:
    return np.abs(y - centre_y(x)) < ROAD_HALF_WIDTH_M


class Scene:
    """A street: asphalt between raised sidewalks, poles, parked cars and building walls (so ICP is constrained)."""

    def __init__(self, seed: int = 0, length_m: float = 120.0, ground_spacing_m: float = 0.5) -> None:
        rng = np.random.default_rng(seed)
        self.rng = np.random.default_rng(seed + 1)
        n_poles = int(length_m / 4)
        px = rng.uniform(-20, length_m + 20, n_poles)
        side = rng.choice([-1.0, 1.0], n_poles)
        self.poles = np.stack([px, centre_y(px) + side * rng.uniform(6, 12, n_poles)], axis=1)
        # Buildings: boxes beside the road with gaps between them; their corners pin ICP along the road.
        boxes = []
        x = -30.0
        while x < length_m + 30:
            w = rng.uniform(5, 12)
            for s in (-1.0, 1.0):
                if rng.random() < 0.8:
                    near = s * rng.uniform(11, 15)
                    boxes.append((x, x + w, near, near + s * rng.uniform(5, 10)))
            x += w + rng.uniform(2, 6)
        self.boxes = boxes
        cx = rng.uniform(0, length_m, int(length_m / 15))
        self.cars = np.stack([cx, centre_y(cx) + rng.choice([-1, 1], len(cx)) * 5.5], axis=1)  # parked beside the road
        self._world_points(length_m, ground_spacing_m)

    def pose(self, x: float) -> NDArray[np.float64]:
        yaw = np.arctan2(4.0 / 25.0 * np.cos(x / 25.0), 1.0)
        pose = np.eye(4)
        c, s = np.cos(yaw), np.sin(yaw)
        pose[:2, :2] = [[c, -s], [s, c]]
        pose[:3, 3] = (x, float(centre_y(np.array([x]))[0]), SENSOR_HEIGHT_M)
        return pose

    def _world_points(self, length_m: float, ground_spacing_m: float) -> None:
        """One fixed world cloud (x, y, z, intensity, label): every scan sees the same surfaces, as a lidar does."""
        rng = self.rng
        # Uniformly scattered, not a lattice: a lattice aliases ICP at multiples of its spacing.
        n = int((length_m + 90) * 90 / ground_spacing_m**2)
        gx = rng.uniform(-45, length_m + 45, n)
        gy = centre_y(gx) + rng.uniform(-45, 45, n)
        road = is_road(gx, gy)
        marking = road & (np.abs(gy - centre_y(gx)) < 0.15)
        parts = [
            (
                gx,
                gy,
                np.where(road, 0.0, CURB_M),
                np.where(marking, 0.85, np.where(road, 0.15, 0.35)) + rng.normal(0, 0.02, gx.size),
                np.where(marking, 60, np.where(road, 40, 48)),
            )
        ]
        for px, py in self.poles:
            k = 60
            ang = rng.uniform(0, 2 * np.pi, k)
            parts.append(
                (
                    px + 0.3 * np.cos(ang),
                    py + 0.3 * np.sin(ang),
                    rng.uniform(CURB_M, 5, k),
                    np.full(k, 0.5),
                    np.full(k, 80),
                )
            )
        for x0, x1, y0, y1 in self.boxes:
            yc = float(centre_y(np.array([(x0 + x1) / 2]))[0])
            lo, hi = yc + min(y0, y1), yc + max(y0, y1)
            k = 150
            for fx, fy in (
                (rng.uniform(x0, x1, k), np.full(k, lo)),
                (rng.uniform(x0, x1, k), np.full(k, hi)),
                (np.full(k, x0), rng.uniform(lo, hi, k)),
                (np.full(k, x1), rng.uniform(lo, hi, k)),
            ):
                parts.append((fx, fy, rng.uniform(CURB_M, 8, k), np.full(k, 0.4), np.full(k, 50)))
        for cx, cy in self.cars:
            k = 200
            parts.append(
                (
                    cx + rng.uniform(-2, 2, k),
                    cy + rng.uniform(-0.9, 0.9, k),
                    rng.uniform(0.3, 1.5, k),
                    np.full(k, 0.3),
                    np.full(k, 10),
                )
            )
        self.points = np.stack([np.concatenate([p[i] for p in parts]) for i in range(3)], axis=1)
        self.intensity = np.clip(np.concatenate([p[3] for p in parts]), 0, 1).astype(np.float32)
        self.labels = np.concatenate([p[4] for p in parts]).astype(np.uint32)

    def scan(self, pose: NDArray[np.float64], labels: bool = True, max_range_m: float = 35.0) -> dict[str, Any]:
        """The world points within range of the sensor, in the sensor frame, as PointCloud2 columns."""
        d = np.hypot(self.points[:, 0] - pose[0, 3], self.points[:, 1] - pose[1, 3])
        near = d < max_range_m
        world = np.concatenate([self.points[near], np.ones((int(near.sum()), 1))], axis=1)
        local = world @ np.linalg.inv(pose).T
        columns: dict[str, Any] = {
            "x": local[:, 0].astype(np.float32),
            "y": local[:, 1].astype(np.float32),
            "z": local[:, 2].astype(np.float32),
            "intensity": self.intensity[near],
        }
        if labels:
            columns["label"] = self.labels[near]
        return columns


def write_drive(
    path: Path,
    n_frames: int = 60,
    step_m: float = 1.0,
    labels: bool = True,
    seed: int = 0,
    ground_spacing_m: float = 0.5,
) -> tuple[Path, Scene, list[NDArray[np.float64]]]:
    """A ROS 2 MCAP of a drive along the scene's road with ground-truth odometry."""
    scene = Scene(seed, length_m=n_frames * step_m, ground_spacing_m=ground_spacing_m)
    poses = [scene.pose(i * step_m) for i in range(n_frames)]
    clouds = [scene.scan(p, labels) for p in poses]
    write_pointcloud2_log(path, clouds, hz=10.0, poses=poses)
    return path, scene, poses


def road_iou(sample: Any, origin: NDArray[np.float64], grid: GridSpec) -> float:
    """IoU of x_full road (> 0.5) against the true road, on observed cells; ``origin`` maps odometry to world."""
    x, y, yaw = sample.meta.pose_xy_yaw
    centres = grid.cell_centres().reshape(-1, 2)
    c, s = np.cos(yaw), np.sin(yaw)
    odom = np.stack([x + c * centres[:, 0] - s * centres[:, 1], y + s * centres[:, 0] + c * centres[:, 1]], axis=1)
    world = odom @ origin[:2, :2].T + origin[:2, 3]
    truth = is_road(world[:, 0], world[:, 1]).reshape(grid.shape)
    observed = sample.x_full[Channel.OBSERVED] > 0.5
    predicted = sample.x_full[Channel.ROAD] > 0.5
    inter = np.count_nonzero(predicted & truth & observed)
    union = np.count_nonzero((predicted | truth) & observed)
    return inter / union


GRID = GridSpec(128, 80.0)
WINDOWS = {"past_m": 20.0, "future_m": 20.0, "stride_m": 5.0}


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[NDArray[np.float64]]]:
    path, _, poses = write_drive(tmp_path_factory.mktemp("drive") / "drive.mcap", n_frames=60)
    return path, poses


@pytest.fixture(scope="module")
def kiss_run(drive: tuple[Path, list[NDArray[np.float64]]]) -> tuple[list[Any], Any]:
    config = IngestConfig(grid=GRID, max_range_m=50.0, icp_threads=1, **WINDOWS)
    run = ingest_log(drive[0], config)
    samples = list(run)
    return samples, run.report


def test_kiss_icp_path_within_two_percent_of_truth(kiss_run: tuple[list[Any], Any]) -> None:
    _, report = kiss_run
    assert report.gt_path_length_m == pytest.approx(59.3, abs=0.1)
    assert abs(report.path_length_m - report.gt_path_length_m) / report.gt_path_length_m < 0.02
    assert (report.frames_read, report.frames_used, report.frames_skipped) == (60, 60, {})
    assert report.odometry == "kiss-icp" and report.labels == "labels" and report.status == "ok"
    assert report.error is None and report.seconds > 0 and report.frames_per_s > 0


def test_samples_by_path_distance_with_stride(kiss_run: tuple[list[Any], Any]) -> None:
    samples, report = kiss_run
    # 59.3 m of path, 20 m behind and ahead, a sample every 5 m: presents at about 20, 25, 30 and 35 m.
    assert report.samples == len(samples) == 4
    s = [sample.extras["path_s_m"] for sample in samples]
    assert s[0] >= 20.0 and all(b - a >= 5.0 for a, b in zip(s, s[1:], strict=False))
    assert [x.meta.frame_index for x in samples] == sorted(x.meta.frame_index for x in samples)


def test_full_road_agrees_with_truth(kiss_run: tuple[list[Any], Any], drive: tuple[Path, Any]) -> None:
    samples, _ = kiss_run
    origin = drive[1][0]  # KISS-ICP's frame is the first sensor pose
    ious = [road_iou(sample, origin, GRID) for sample in samples]
    assert min(ious) >= 0.9, ious


def test_states_past_inside_full_unseen_half_and_metadata(kiss_run: tuple[list[Any], Any]) -> None:
    samples, _ = kiss_run
    for sample in samples:
        for state in (sample.x_past, sample.x_full):
            assert state.shape == (6, 128, 128) and state.dtype == np.float32
            unseen = state[Channel.OBSERVED] < 0.5
            assert np.all(state[Channel.ROAD][unseen] == 0.5)
            assert np.all((state >= 0) & (state <= 1))
        past_obs, full_obs = sample.x_past[Channel.OBSERVED] > 0.5, sample.x_full[Channel.OBSERVED] > 0.5
        assert not np.any(past_obs & ~full_obs)
        assert full_obs.sum() > past_obs.sum()
        # The present is the origin of the trajectory; past poses lie behind (x < 0), future ahead.
        n_past = int(sample.extras["past_frames"])
        assert np.allclose(sample.trajectory[n_past - 1], 0.0, atol=1e-5)
        assert np.all(sample.trajectory[: n_past - 1, 0] < 0) and np.all(sample.trajectory[n_past:, 0] > 0)
        # Ahead of the ego (rows above the centre) is unobserved in the past beyond lidar range, seen in full.
        assert past_obs[:8].mean() < full_obs[:8].mean()
        assert sample.meta.labels_source == "labels" and sample.meta.odometry == "kiss-icp"
        assert sample.meta.log_name == "drive.mcap"


def test_log_poses_give_the_true_path(drive: tuple[Path, list[NDArray[np.float64]]]) -> None:
    config = IngestConfig(grid=GridSpec(64, 80.0), odometry="log", **WINDOWS)
    run = ingest_log(drive[0], config)
    samples = list(run)
    assert run.report.odometry == "log" and len(samples) == 4
    assert run.report.path_length_m == pytest.approx(run.report.gt_path_length_m, rel=1e-6)
    assert samples[0].meta.pose_xy_yaw[0] == pytest.approx(drive[1][samples[0].meta.frame_index][0, 3])


def test_already_stored_frames_are_not_composed(drive: tuple[Path, list[NDArray[np.float64]]]) -> None:
    first = list(ingest_log(drive[0], IngestConfig(grid=GridSpec(64, 80.0), odometry="log", **WINDOWS)))
    stored = frozenset(s.meta.frame_index for s in first[:2])
    run = ingest_log(
        drive[0], IngestConfig(grid=GridSpec(64, 80.0), odometry="log", skip_sample_frames=stored, **WINDOWS)
    )
    rest = list(run)
    assert run.report.samples_existing == 2 and run.report.samples == 2
    assert [s.meta.frame_index for s in rest] == [s.meta.frame_index for s in first[2:]]
    assert np.array_equal(rest[0].x_full, first[2].x_full)


def test_truncated_log_keeps_the_readable_samples(tmp_path: Path) -> None:
    path, _, _ = write_drive(tmp_path / "cut.mcap", n_frames=60)
    truncate_file(path, 0.8)
    run = ingest_log(path, IngestConfig(grid=GridSpec(64, 80.0), odometry="log", **WINDOWS))
    samples = list(run)
    assert run.report.status == "partial" and run.report.error
    assert 0 < run.report.frames_read < 60
    assert 1 <= len(samples) < 4


def test_unlabelled_log_uses_the_geometric_road(tmp_path: Path) -> None:
    path, _, poses = write_drive(tmp_path / "plain.mcap", n_frames=50, labels=False)
    config = IngestConfig(grid=GRID, odometry="log", past_m=15.0, future_m=15.0, stride_m=10.0)
    run = ingest_log(path, config)
    samples = list(run)
    assert run.report.labels == "geometric" and samples
    assert all(s.meta.labels_source == "geometric" for s in samples)
    identity = np.eye(4)
    assert min(road_iou(s, identity, GRID) for s in samples) > 0.75


def test_bad_points_are_dropped_and_tiny_frames_skipped(tmp_path: Path) -> None:
    scene = Scene(seed=5, length_m=30)
    poses = [scene.pose(float(i)) for i in range(30)]
    clouds = []
    for i, pose in enumerate(poses):
        columns = scene.scan(pose)
        if i == 10:
            columns = {k: v[:1].copy() for k, v in columns.items()}  # a one-point frame
        elif i % 7 == 0:
            columns["x"][:3] = [np.nan, np.inf, 1e9]
        clouds.append(columns)
    write_pointcloud2_log(tmp_path / "bad.mcap", clouds, poses=poses)
    run = ingest_log(
        tmp_path / "bad.mcap",
        IngestConfig(grid=GridSpec(64, 80.0), odometry="log", past_m=5.0, future_m=5.0, stride_m=2.0),
    )
    samples = list(run)
    report = run.report
    assert report.frames_skipped == {"too_few_points": 1} and report.frames_used == 29
    assert report.points_dropped == {"invalid_coordinates": 3 * 5}  # frames 0, 7, 14, 21 and 28
    assert samples and all(np.all(np.isfinite(s.x_full)) for s in samples)


def test_simulated_log_meets_the_acceptance_figures(tmp_path: Path) -> None:
    """On sim.log's drive (ray-cast 32-beam lidar, parked and moving cars): KISS-ICP path within 2 % of the
    truth, and x_full road IoU at least 0.9 against the world's true road on observed cells."""
    sim_log = pytest.importorskip("sim.log")
    from perception.odometry import pose_xy_yaw
    from perception.reader import open_log
    from sim.truth import read_truth

    path = tmp_path / "sim.mcap"
    config = sim_log.SimConfig(seed=2, duration_s=10.0, beams=32, columns=900, moving_cars=4, max_range_m=60)
    sim_log.simulate_log(path, config)
    truth = read_truth(path)
    assert truth is not None
    with open_log(path) as reader:
        true_pose = {f.index: f.gt_pose for f in reader}
    # A 0.3 m voxel: KISS-ICP's default (max range / 100 = 0.6 m) reads this sparse 32-beam drive 1.6 % short.
    run = ingest_log(path, IngestConfig(grid=GRID, icp_threads=1, max_range_m=60.0, voxel_size_m=0.3, **WINDOWS))
    samples = list(run)
    report = run.report
    assert report.gt_path_length_m is not None and report.gt_path_length_m > 50
    assert abs(report.path_length_m - report.gt_path_length_m) / report.gt_path_length_m < 0.02
    assert len(samples) >= 4
    for sample in samples:
        # Compare around the present's true pose: the sample is built in its own (odometry) frame.
        true_road = truth.true_road(pose_xy_yaw(true_pose[sample.meta.frame_index]), GRID)[Channel.ROAD] > 0.5
        observed = sample.x_full[Channel.OBSERVED] > 0.5
        predicted = sample.x_full[Channel.ROAD] > 0.5
        iou = np.count_nonzero(predicted & true_road & observed) / np.count_nonzero((predicted | true_road) & observed)
        assert iou >= 0.9, (sample.meta.frame_index, iou)


def test_real_kitti_scans_give_a_17_m_path_and_a_plausible_road(kitti_dir: Path, tmp_path: Path) -> None:
    """22 real HDL-64E scans (unlabelled, no poses): KISS-ICP path about 17 m, geometric road along the drive."""
    from perception.convert import convert_folder

    log = tmp_path / "kitti.mcap"
    convert_folder(kitti_dir, log, "pcd")
    grid = GridSpec(256, 80.0)
    run = ingest_log(log, IngestConfig(grid=grid, past_m=6.0, future_m=6.0, stride_m=2.0, icp_threads=1))
    samples = list(run)
    report = run.report
    assert report.status == "ok" and report.frames_read == 22 and report.labels == "geometric"
    assert report.path_length_m == pytest.approx(17.0, rel=0.15)
    assert samples
    for sample in samples:
        observed = sample.x_full[Channel.OBSERVED] > 0.5
        road = (sample.x_full[Channel.ROAD] > 0.5) & observed
        assert 0.2 < road.sum() / observed.sum() < 0.8
        # The street runs ahead and behind: road directly in front of and behind the car, 5-10 m out.
        assert road[128 - 32 : 128 - 16, 124:132].mean() > 0.8 and road[128 + 16 : 128 + 32, 124:132].mean() > 0.8
        # ... and buildings / parked cars 15-25 m to the sides are not road.
        sides = np.r_[road[100:156, 128 - 80 : 128 - 48].ravel(), road[100:156, 128 + 48 : 128 + 80].ravel()]
        side_observed = np.r_[
            observed[100:156, 128 - 80 : 128 - 48].ravel(), observed[100:156, 128 + 48 : 128 + 80].ravel()
        ]
        assert sides[side_observed].mean() < 0.5


def test_a_standing_car_adds_no_frames_and_no_path(tmp_path: Path) -> None:
    scene = Scene(seed=6, length_m=30)
    xs = [float(i) for i in range(10)] + [9.0] * 10 + [float(i) for i in range(10, 20)]  # a 10-frame stop
    poses = [scene.pose(x) for x in xs]
    write_pointcloud2_log(tmp_path / "stop.mcap", [scene.scan(p) for p in poses], poses=poses)
    config = IngestConfig(grid=GridSpec(64, 80.0), odometry="log", past_m=5.0, future_m=5.0, stride_m=2.0)
    run = ingest_log(tmp_path / "stop.mcap", config)
    samples = list(run)
    assert run.report.frames_skipped == {"stationary": 10} and run.report.frames_used == 20
    assert run.report.path_length_m == pytest.approx(run.report.gt_path_length_m, rel=1e-6)
    assert run.report.peak_kept_frames <= 12 and samples
