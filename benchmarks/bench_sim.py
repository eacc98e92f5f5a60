"""Simulator throughput, KISS-ICP tracking over a long drive, and realism against real HDL-64 scans.

1. A 60 s (quick: 15 s), 10 Hz, 32-beam drive: scans/s and points/s (target: at least 10 scans/s on a 2-core box),
   resident memory sampled during the run (streamed: it must stay flat), and the anchor of the same run, KISS-ICP
   registering those very scans, as a ratio.
2. KISS-ICP over that drive: end error as a share of the true path length (acceptance: under 1.5 %).
3. One 64-beam simulated scan against the real HDL-64E scans in ../shared/data/kitti-hdl64-22 (skipped when
   absent): points per scan, range and intensity histograms, and the share of ground points.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from benchmarks._results import record
from sim.labels import GROUND_LABELS
from sim.lidar import LidarCaster, LidarModel
from sim.log import SimConfig, simulate_log
from sim.route import plan_route
from sim.tracking import track_log
from sim.world import SENSOR_HEIGHT_M, generate_world

KITTI_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti-hdl64-22"
RANGE_BINS = np.array([0, 5, 10, 20, 30, 50, 80, 120])
INTENSITY_BINS = np.array([0, 0.1, 0.2, 0.3, 0.4, 0.6, 0.8, 1.0001])
GROUND_BAND_M = 0.3  # a point within this of the ground plane under the sensor counts as ground (both sides)


def _rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _read_pcd(path: Path) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """x, y, z, intensity from a binary PCD with four float32 fields (the layout of the shared scans)."""
    raw = path.read_bytes()
    end = raw.index(b"DATA binary\n") + len(b"DATA binary\n")
    header = raw[:end].decode("ascii")
    fields = next(line.split()[1:] for line in header.splitlines() if line.startswith("FIELDS"))
    body = raw[end:]
    data = np.frombuffer(body[: len(body) // 4 * 4], dtype=np.float32)
    data = data[: len(data) // len(fields) * len(fields)].reshape(-1, len(fields))
    xyz = data[:, [fields.index("x"), fields.index("y"), fields.index("z")]]
    return xyz, data[:, fields.index("intensity")]


@dataclass
class ScanProfile:
    """What a scan looks like, in figures that compare across sensors and worlds."""

    points: float
    range_median_m: float
    range_hist: list[float]
    intensity_median: float
    intensity_hist: list[float]
    ground_fraction: float

    @classmethod
    def mean(cls, profiles: list[ScanProfile]) -> ScanProfile:
        def avg(name: str) -> object:
            values = np.mean([getattr(p, name) for p in profiles], axis=0)
            return np.round(values, 3).tolist()

        return cls(**{f: avg(f) for f in cls.__dataclass_fields__})  # type: ignore[arg-type]


def _profile(xyz: NDArray[np.float32], intensity: NDArray[np.float32]) -> ScanProfile:
    r = np.linalg.norm(xyz, axis=1)
    ok = r > 0.5
    xyz, intensity, r = xyz[ok], intensity[ok], r[ok]
    ground = np.abs(xyz[:, 2] + SENSOR_HEIGHT_M) < GROUND_BAND_M
    return ScanProfile(
        points=float(len(r)),
        range_median_m=round(float(np.median(r)), 2),
        range_hist=np.round(np.histogram(r, RANGE_BINS)[0] / len(r), 3).tolist(),
        intensity_median=round(float(np.median(intensity)), 3),
        intensity_hist=np.round(np.histogram(np.clip(intensity, 0, 1), INTENSITY_BINS)[0] / len(r), 3).tolist(),
        ground_fraction=round(float(ground.mean()), 3),
    )


def throughput_and_tracking(quick: bool) -> None:
    duration = 15.0 if quick else 60.0
    config = SimConfig(seed=21, world="grid", duration_s=duration, beams=32, hz=10.0)
    generate_world(config.world, config.seed, config.size_m, config.cell_m)  # world generation is timed apart
    rss: list[float] = []

    def sample_memory(done: int, total: int) -> None:
        if done % 25 == 0 or done == total:
            rss.append(_rss_mib())

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "drive.mcap"
        summary = simulate_log(path, config, on_progress=sample_memory)
        print(
            f"sim: {summary.frames} scans of {config.beams} beams in {summary.seconds:.1f} s = "
            f"{summary.scans_per_s:.1f} scans/s (target >= 10), {summary.points_per_s / 1e6:.2f} M points/s, "
            f"{summary.points_per_frame:.0f} points/scan, {summary.bytes / 1e6:.0f} MB"
        )
        print(f"sim: resident memory during the run {rss[0]:.0f} -> {rss[-1]:.0f} MiB (max {max(rss):.0f})")
        result = track_log(path)
    icp_rate = result.frames / result.seconds
    print(
        f"kiss-icp: {result.frames} scans, path {result.path_length_m:.1f} m, end error {result.end_error_m:.2f} m "
        f"= {100 * result.end_error_fraction:.2f} % of the path (acceptance < 1.5 %)"
    )
    print(f"anchor kiss-icp {icp_rate:.1f} scans/s; ratio sim/kiss-icp = {summary.scans_per_s / icp_rate:.2f}")
    drive = f"{duration:g} s grid drive, {config.beams} beams, {config.hz:g} Hz"
    record(
        "simulator scans/s",
        summary.scans_per_s,
        "scans/s",
        baseline="KISS-ICP on the same scans",
        baseline_value=icp_rate,
        note=drive,
    )
    record(
        "KISS-ICP end error",
        100 * result.end_error_fraction,
        "% of path",
        baseline="acceptance limit",
        baseline_value=1.5,
        note=f"{drive}, {result.path_length_m:.0f} m",
    )


def realism() -> None:
    world = generate_world("grid", 22)
    route = plan_route(world.network, np.random.default_rng(3), 10.0)
    pose = route.pose(5.0)
    z = float(world.ground_height(np.array([pose.x]), np.array([pose.y]))[0]) + SENSOR_HEIGHT_M
    caster = LidarCaster(LidarModel(beams=64, columns=2048), world.surface, world.scene)
    started = time.perf_counter()
    scan = caster.scan((pose.x, pose.y, z), pose.yaw, np.random.default_rng(0))
    cast_s = time.perf_counter() - started
    sim = _profile(scan.xyz, scan.intensity)
    by_label = float(np.isin(scan.label, GROUND_LABELS).mean())
    print(f"realism: one 64-beam x 2048-column scan cast in {cast_s * 1000:.0f} ms")
    print(f"realism sim  : {sim} (ground by label {by_label:.3f})")
    scans = sorted(KITTI_DIR.glob("*.pcd")) if KITTI_DIR.is_dir() else []
    if not scans:
        print(f"realism: no real scans at {KITTI_DIR}; comparison skipped")
        return
    real = ScanProfile.mean([_profile(*_read_pcd(p)) for p in scans])
    print(f"realism real : {real} (mean of {len(scans)} HDL-64E scans)")
    print(f"realism: range bins {RANGE_BINS.tolist()} m, intensity bins {INTENSITY_BINS.round(2).tolist()}")
    print(
        f"realism ratios sim/real: points {sim.points / real.points:.2f}, "
        f"median range {sim.range_median_m / real.range_median_m:.2f}, "
        f"median intensity {sim.intensity_median / real.intensity_median:.2f}, "
        f"ground fraction {sim.ground_fraction / real.ground_fraction:.2f}"
    )


def main(quick: bool) -> None:
    throughput_and_tracking(quick)
    realism()


if __name__ == "__main__":
    main(quick=True)
