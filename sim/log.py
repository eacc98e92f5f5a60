"""Drive a simulated world and write the drive as an MCAP log (ROS 2 profile, zstd chunks).

Topics: ``/lidar/points`` (``sensor_msgs/msg/PointCloud2``, sensor frame ``lidar``: x, y, z, intensity float32
and label uint32) and ``/odom/ground_truth`` (``nav_msgs/msg/Odometry``: the true sensor pose in frame ``map``,
written at twice the scan rate). Attachment ``world_truth.npz`` holds the world's road, intensity and label
rasters; the metadata record ``pwm.world`` holds their world-to-raster transform (see ``sim.truth``), the sensor
and traffic values the drive used, and every parameter of the world as JSON (``params``, see ``sim.params``).

Precedence of the sensor (beams, mount height, range noise, dropout, intensity gain) and of the number of moving
cars: a value the caller sets in ``SimConfig`` wins; one left unset comes from the world's parameters, so a random
world draws its sensor from its seed, and a named style uses ``sim.presets.DEFAULT_SENSOR`` (the config defaults).

Scans are cast and written one at a time, so memory stays flat however long the drive. The same config gives a
byte-identical file.
"""

from __future__ import annotations

import io
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from mcap.records import Schema
from mcap.writer import CompressionType
from mcap_ros2.writer import Writer
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from sim import messages
from sim.errors import InvalidSimConfigError, OutputPathError
from sim.lidar import LidarCaster, LidarModel
from sim.presets import DEFAULT_MOVING_CARS, DEFAULT_SENSOR
from sim.randomise import WORLDS, draw_world_params
from sim.route import Pose2D, Route, plan_route
from sim.shutter import rolling_scan
from sim.traffic import Traffic
from sim.truth import TRUTH_ATTACHMENT, WORLD_METADATA
from sim.world import DEFAULT_CELL_M, World, generate_world

log = logging.getLogger(__name__)

POINTS_TOPIC = "/lidar/points"
ODOM_TOPIC = "/odom/ground_truth"
SENSOR_FRAME = "lidar"
MAP_FRAME = "map"
START_NS = 1_700_000_000 * 1_000_000_000  # fixed start time: logs of the same config are byte-identical
CHUNK_BYTES = 4 * 1024 * 1024

ProgressFn = Callable[[int, int], None]


class SimConfig(BaseModel):
    """Everything that decides a simulated log."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    seed: int = Field(0, ge=0, le=2**32 - 1)
    world: str = Field("grid", description="a named style (grid, suburban, rural) or random, random-holdout")
    duration_s: float = Field(20.0, gt=0, le=3600)
    beams: int = Field(DEFAULT_SENSOR.beams, ge=4, le=128)
    hz: float = Field(10.0, ge=1, le=30)
    columns: int = Field(1800, ge=90, le=8192, description="azimuth steps per revolution")
    fov_up_deg: float | None = None
    fov_down_deg: float | None = None
    max_range_m: float = Field(100.0, ge=5, le=300)
    size_m: float = Field(600.0, ge=200, le=2000)
    cell_m: float = Field(DEFAULT_CELL_M, ge=0.1, le=1.0)
    moving_cars: int = Field(DEFAULT_MOVING_CARS, ge=0, le=200)
    v_min: float = Field(5.0, gt=0, le=40)
    v_max: float = Field(15.0, gt=0, le=40)
    range_noise_m: float = Field(DEFAULT_SENSOR.range_noise_m, ge=0, le=1)
    dropout: float = Field(DEFAULT_SENSOR.dropout, ge=0, lt=1)
    sensor_height_m: float = Field(DEFAULT_SENSOR.mount_height_m, ge=0.3, le=5.0, description="lidar above the road")
    intensity_gain: float = Field(DEFAULT_SENSOR.intensity_gain, gt=0, le=5.0)
    tilt_sd_deg: float = Field(0.3, ge=0, le=5, description="pitch/roll sway of the sensor on its car")
    labels: bool = Field(
        True, description="write per-point SemanticKITTI labels (off: an unlabelled drive, as real logs are)"
    )
    rolling_shutter: bool = Field(
        False,
        description="fire the columns over the sweep period while the car moves, each point in the sensor frame "
        "of its firing time, with a per-point time field t (float32 s since the sweep start)",
    )

    @field_validator("world")
    @classmethod
    def _known_style(cls, value: str) -> str:
        if value not in WORLDS:
            raise ValueError(f"unknown world style {value!r}; choose one of {', '.join(WORLDS)}")
        return value

    @model_validator(mode="after")
    def _speeds(self) -> SimConfig:
        if self.v_min > self.v_max:
            raise ValueError(f"v_min ({self.v_min}) must not exceed v_max ({self.v_max})")
        return self

    @classmethod
    def build(cls, **values: object) -> SimConfig:
        """Like the constructor, but a bad value raises ``InvalidSimConfigError`` with a one-line message."""
        try:
            return cls.model_validate(values)
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(p) for p in first["loc"]) or "config"
            raise InvalidSimConfigError(f"{where}: {first['msg']}") from None

    def resolved(self) -> SimConfig:
        """This config with each sensor and traffic value the caller left unset taken from the world's parameters
        (see the module docstring); values the caller set stay as they are."""
        params = draw_world_params(self.world, self.seed)
        drawn: dict[str, object] = {
            "beams": params.sensor.beams,
            "sensor_height_m": params.sensor.mount_height_m,
            "range_noise_m": params.sensor.range_noise_m,
            "dropout": params.sensor.dropout,
            "intensity_gain": params.sensor.intensity_gain,
            "moving_cars": params.scene.moving_cars,
        }
        unset = {key: value for key, value in drawn.items() if key not in self.model_fields_set}
        return self.model_copy(update=unset) if unset else self

    def lidar(self) -> LidarModel:
        """The sensor: each field of ``LidarModel`` this config has takes the config's value, the rest their
        defaults."""
        return LidarModel(
            **{f.name: getattr(self, f.name) for f in fields(LidarModel) if f.name in SimConfig.model_fields}
        )

    @property
    def frames(self) -> int:
        return max(int(np.floor(self.duration_s * self.hz + 1e-9)), 1)


class SimSummary(BaseModel):
    """What a simulation wrote, and how fast."""

    path: str
    world: str
    seed: int
    frames: int
    duration_s: float
    path_length_m: float
    points_per_frame: float
    points: int
    seconds: float
    scans_per_s: float
    points_per_s: float
    bytes: int
    beams: int
    hz: float


def _check_output(path: Path) -> None:
    if path.exists() and path.is_dir():
        raise OutputPathError(f"output path {path} is a directory")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise OutputPathError(f"output folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise OutputPathError(f"output folder {parent} is not writable")
    if path.exists() and not os.access(path, os.W_OK):
        raise OutputPathError(f"output file {path} is not writable")


def truth_npz(world: World) -> bytes:
    """The attachment: road (bool), intensity (uint8, value / 255) and SemanticKITTI label rasters."""
    return _truth_npz(world.style, world.seed, world.size_m, world.raster_cell_m)


@lru_cache(maxsize=4)
def _truth_npz(style: str, seed: int, size_m: float, cell_m: float) -> bytes:
    # Compressing the rasters takes about a second; logs of the same world share the bytes.
    world = generate_world(style, seed, size_m, cell_m)
    buf = io.BytesIO()
    np.savez_compressed(
        buf,
        road=world.road_raster,
        intensity_u8=np.round(world.intensity_raster * 255).astype(np.uint8),
        labels=world.label_raster,
    )
    return buf.getvalue()


def world_metadata(world: World, config: SimConfig) -> dict[str, str]:
    """The ``pwm.world`` record: raster transform, the sensor and traffic used (``config`` resolved, see
    ``SimConfig.resolved``) and the world's parameters as drawn."""
    ox, oy = world.raster_origin_xy
    rows, cols = world.surface.shape
    return {
        "origin_x": repr(float(ox)),
        "origin_y": repr(float(oy)),
        "cell_m": repr(float(world.raster_cell_m)),
        "rows": str(rows),
        "cols": str(cols),
        "style": world.style,
        "seed": str(world.seed),
        "size_m": repr(float(world.size_m)),
        "convention": "col = floor((x - origin_x) / cell_m), row = floor((y - origin_y) / cell_m); frame map",
        "beams": str(config.beams),
        "hz": repr(float(config.hz)),
        "sensor_height_m": repr(float(config.sensor_height_m)),
        "range_noise_m": repr(float(config.range_noise_m)),
        "dropout": repr(float(config.dropout)),
        "intensity_gain": repr(float(config.intensity_gain)),
        "moving_cars": str(config.moving_cars),
        "family": world.params.family,
        "setting": world.params.setting,
        "layout": world.params.layout.kind,
        "params": world.params.to_json(),
    }


def _sway(rng: np.random.Generator, count: int, sd: float) -> tuple[np.ndarray, np.ndarray]:
    """Pitch and roll per scan: a slow AR(1) sway of standard deviation ``sd`` (a car rocking on its springs).

    Besides realism it matters for scan matching: a perfectly rigid sensor paints the same rings on the ground
    every scan, and those rings pull ICP towards zero motion on open roads.
    """
    rho = 0.9
    out = np.zeros((2, count))
    if sd > 0:
        shocks = rng.standard_normal((2, count)) * sd * np.sqrt(1 - rho**2)
        out[:, 0] = rng.standard_normal(2) * sd
        for k in range(1, count):
            out[:, k] = rho * out[:, k - 1] + shocks[:, k]
    return out[0], out[1]


@dataclass(frozen=True)
class _Drive:
    """Everything a drive's frames are made from: the world, the route through it, the other cars, the lidar and
    the random streams of its noise and its sway."""

    config: SimConfig
    world: World
    route: Route
    traffic: Traffic
    caster: LidarCaster
    noise: np.random.Generator
    pitch: NDArray[np.float64]
    roll: NDArray[np.float64]

    def attitude(self, i: int, halfway: bool) -> tuple[float, float]:
        """(pitch, roll) at scan ``i``, or halfway to the next (odometry runs at twice the scan rate)."""
        if not halfway:
            return float(self.pitch[i]), float(self.roll[i])
        return float(0.5 * (self.pitch[i] + self.pitch[i + 1])), float(0.5 * (self.roll[i] + self.roll[i + 1]))


def _prepare_drive(config: SimConfig, world: World) -> _Drive:
    """The drive of ``config`` through ``world``, each random part from its own stream (seed, 10..13)."""
    route = plan_route(
        world.network,
        np.random.default_rng([config.seed, 10]),
        config.duration_s,
        config.v_min,
        config.v_max,
        start_speed=config.v_min,
    )
    start = route.pose(0.0)
    traffic = Traffic.spawn(
        world.network,
        world.surface,
        np.random.default_rng([config.seed, 11]),
        config.moving_cars,
        config.duration_s + 1.0,
        (start.x, start.y),
    )
    caster = LidarCaster(config.lidar(), world.surface, world.scene)
    noise = np.random.default_rng([config.seed, 12])
    pitch, roll = _sway(np.random.default_rng([config.seed, 13]), config.frames + 1, np.deg2rad(config.tilt_sd_deg))
    return _Drive(config, world, route, traffic, caster, noise, pitch, roll)


@dataclass(frozen=True)
class _Channels:
    """The log's two message schemas, as registered with its writer."""

    cloud: Schema
    odometry: Schema


def _scan(drive: _Drive, t: float, ns: int, pose: Pose2D, z: float, pitch: float, roll: float) -> tuple[Any, int]:
    """The point cloud message of the scan at ``t`` (stamped ``ns``), and how many points it holds."""
    cfg = drive.config
    times = None
    if cfg.rolling_shutter:
        scan, times = rolling_scan(
            drive.caster,
            drive.route,
            drive.world,
            t,
            1.0 / cfg.hz,
            drive.noise,
            drive.traffic.boxes_at,
            pitch,
            roll,
            cfg.sensor_height_m,
        )
    else:
        dynamic = drive.traffic.boxes_at(t, (pose.x, pose.y))
        scan = drive.caster.scan((pose.x, pose.y, z), pose.yaw, drive.noise, dynamic, pitch, roll)
    label = scan.label if cfg.labels else None
    return messages.pointcloud2(ns, SENSOR_FRAME, scan.xyz, scan.intensity, label, times), len(scan.xyz)


def _write_frame(writer: Writer, channels: _Channels, drive: _Drive, i: int) -> int:
    """Frame ``i``: the odometry at its scan and halfway to the next, and the scan; returns the scan's points."""
    cfg = drive.config
    t = i / cfg.hz
    points = 0
    for k, tk in enumerate((t, t + 0.5 / cfg.hz)):
        pose = drive.route.pose(tk)
        pitch, roll = drive.attitude(i, halfway=k == 1)
        ahead = drive.route.pose(tk + 0.05)
        yaw_rate = float(np.angle(np.exp(1j * (ahead.yaw - pose.yaw)))) / 0.05
        z = float(drive.world.ground_height(np.array([pose.x]), np.array([pose.y]))[0]) + cfg.sensor_height_m
        ns = START_NS + int(round(tk * 1e9))
        msg = messages.odometry(
            ns,
            MAP_FRAME,
            SENSOR_FRAME,
            (pose.x, pose.y, z),
            pose.yaw,
            (pose.speed, 0.0, 0.0),
            yaw_rate,
            pitch=pitch,
            roll=roll,
        )
        writer.write_message(ODOM_TOPIC, channels.odometry, msg, log_time=ns, publish_time=ns, sequence=2 * i + k)
        if k == 0:
            cloud, points = _scan(drive, t, ns, pose, z, pitch, roll)
            writer.write_message(POINTS_TOPIC, channels.cloud, cloud, log_time=ns, publish_time=ns, sequence=i)
    return points


def _write_log(tmp: Path, drive: _Drive, on_progress: ProgressFn | None) -> int:
    """The whole drive as an MCAP file at ``tmp``; returns the points written."""
    config, points = drive.config, 0
    with open(tmp, "wb") as stream:
        writer = Writer(stream, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        channels = _Channels(
            cloud=writer.register_msgdef(messages.POINTCLOUD2, messages.POINTCLOUD2_DEF),
            odometry=writer.register_msgdef(messages.ODOMETRY, messages.ODOMETRY_DEF),
        )
        writer.add_metadata(WORLD_METADATA, world_metadata(drive.world, config))
        writer.add_attachment(START_NS, START_NS, TRUTH_ATTACHMENT, "application/x-npz", truth_npz(drive.world))
        for i in range(config.frames):
            points += _write_frame(writer, channels, drive, i)
            if on_progress is not None:
                on_progress(i + 1, config.frames)
        writer.finish()
    return points


def simulate_log(path: str | os.PathLike[str], config: SimConfig, on_progress: ProgressFn | None = None) -> SimSummary:
    """Simulate ``config`` and write it to ``path`` (written under a temporary name, then moved into place)."""
    out = Path(path)
    _check_output(out)
    config = config.resolved()
    world = generate_world(config.world, config.seed, config.size_m, config.cell_m)
    started = time.perf_counter()
    drive = _prepare_drive(config, world)
    tmp = out.with_name(f".{out.name}.partial")
    frames = config.frames
    try:
        points = _write_log(tmp, drive, on_progress)
        os.replace(tmp, out)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise OutputPathError(f"cannot write {out}: {exc.strerror or exc}") from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    seconds = time.perf_counter() - started
    length = drive.route.length_until((frames - 1) / config.hz)
    summary = SimSummary(
        path=str(out),
        world=config.world,
        seed=config.seed,
        frames=frames,
        duration_s=frames / config.hz,
        path_length_m=round(length, 3),
        points_per_frame=round(points / frames, 1),
        points=points,
        seconds=round(seconds, 3),
        scans_per_s=round(frames / max(seconds, 1e-9), 2),
        points_per_s=round(points / max(seconds, 1e-9), 1),
        bytes=out.stat().st_size,
        beams=config.beams,
        hz=config.hz,
    )
    log.info("simulated %s: %d frames, %.0f m, %.1f scans/s", out, frames, length, summary.scans_per_s)
    return summary
