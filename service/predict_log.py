"""A world model's predictions along a drive, written as a drive log that Foxglove and ROS tools open as they are.

``predict_log`` ingests the log as ``pwm evaluate --log`` does (``service.evaluation.log_ingest_config``: the
model's geometry, the training logs' road labels), one state every ``every_m`` metres of path, samples N worlds
per state through the configured inference backend and writes one MCAP (``docs/foxglove.md`` lists its topics):

* ``/pwm/tf``: ``foxglove.FrameTransform`` world → base_link, the ego pose of each state, and the same as
  ``tf2_msgs/msg/TFMessage`` on ``/tf`` for ROS tools;
* ``/pwm/grid/{x_past,mean,std,sample_K}``: ``foxglove.Grid`` in the world frame at the state's pose;
* ``/pwm/map/...``: the same rasters as ``nav_msgs/msg/OccupancyGrid`` (road probability 0–100, unseen −1; the
  std grid as 200 × std, so the widest spread a probability can have, 0.5, is 100).

Messages go through the official writers: ``mcap_ros2``'s for the CDR messages, ``mcap_protobuf``'s schema
registration and protobuf's own serialiser for the Foxglove ones, into the one MCAP writer the ROS 2 writer opens.
The file is written beside the target and renamed into place at the end, so a failed run leaves nothing behind.
Nothing is stored in the replay buffer.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel

from durable.atomic import atomic_output
from perception.grid import Channel, GridSpec
from perception.sample import BevSample
from service.errors import InvalidArgumentsError
from service.settings import Settings

TF_TOPIC = "/pwm/tf"
ROS_TF_TOPIC = "/tf"
GRID_PREFIX = "/pwm/grid/"
MAP_PREFIX = "/pwm/map/"
METADATA_NAME = "pwm.prediction"

# (frames read, frames expected or None, states written so far)
PredictProgress = Callable[[int, int | None, int], None]


class PredictionSummary(BaseModel):
    """What ``pwm predict`` wrote."""

    log: str
    out: str
    version: str
    backend: str
    backend_warning: str | None
    n_samples: int
    shown_samples: int
    every_m: float
    grid_size: int
    extent_m: float
    labels: str
    frames_read: int
    path_length_m: float
    ingest_status: str
    states: int
    topics: dict[str, int]  # messages per topic
    bytes: int
    seconds: float
    states_per_s: float


def grid_names(shown_samples: int) -> list[str]:
    """The rasters written per state, in topic order."""
    return ["x_past", "mean", "std", *(f"sample_{k}" for k in range(shown_samples))]


def topic_names(shown_samples: int) -> list[str]:
    names = grid_names(shown_samples)
    return [TF_TOPIC, ROS_TF_TOPIC, *(GRID_PREFIX + n for n in names), *(MAP_PREFIX + n for n in names)]


class PredictionWriter:
    """One MCAP holding the Foxglove (protobuf) and ROS 2 (CDR) messages of a prediction run."""

    def __init__(self, stream: Any, grid: GridSpec, shown_samples: int) -> None:
        from mcap.writer import CompressionType
        from mcap_ros2.writer import Writer

        from perception.world_messages import OCCUPANCY_GRID, OCCUPANCY_GRID_DEF, TF_MESSAGE, TF_MESSAGE_DEF

        self.grid = grid
        self.shown = shown_samples
        self.ros = Writer(stream, compression=CompressionType.ZSTD)
        self.occupancy_schema = self.ros.register_msgdef(OCCUPANCY_GRID, OCCUPANCY_GRID_DEF)
        self.tf_schema = self.ros.register_msgdef(TF_MESSAGE, TF_MESSAGE_DEF)
        # Each support library opens an MCAP writer of its own; one file has one, so the protobuf messages use the
        # one the ROS 2 writer opened (mcap_protobuf's registration, protobuf's serialiser).
        self.mcap = self.ros._writer
        self._proto_channels: dict[str, int] = {}
        self.counts: dict[str, int] = dict.fromkeys(topic_names(shown_samples), 0)

    def _write_proto(self, topic: str, message: Any, ns: int) -> None:
        from mcap.well_known import MessageEncoding
        from mcap_protobuf.schema import register_schema

        channel = self._proto_channels.get(topic)
        if channel is None:
            schema_id = register_schema(self.mcap, type(message))
            channel = self.mcap.register_channel(topic, MessageEncoding.Protobuf, schema_id)
            self._proto_channels[topic] = channel
        self.mcap.add_message(channel, log_time=ns, data=message.SerializeToString(), publish_time=ns)
        self.counts[topic] += 1

    def _write_ros(self, topic: str, message: dict[str, Any], ns: int, schema: Any = None) -> None:
        self.ros.write_message(topic, schema or self.occupancy_schema, message, log_time=ns, publish_time=ns)
        self.counts[topic] += 1

    def write_state(self, sample: BevSample, worlds: NDArray[np.float32]) -> None:
        """The ego transform and every grid of one state; ``worlds`` is the model's (n, 2, H, W)."""
        from perception.world_messages import (
            foxglove_grid,
            frame_transform,
            grid_placement,
            occupancy_grid,
            occupancy_values,
            tf_message,
        )

        ns = int(sample.meta.timestamp_ns)
        pose = sample.meta.pose_xy_yaw
        placement = grid_placement(pose, self.grid)
        past = sample.x_past
        road, intensity = worlds[:, 0], worlds[:, 1]
        std = road.std(axis=0)
        rasters: dict[str, tuple[dict[str, NDArray[np.floating]], NDArray[np.int8]]] = {
            "x_past": (
                {
                    "road": past[Channel.ROAD],
                    "intensity": past[Channel.INTENSITY],
                    "observed": past[Channel.OBSERVED],
                },
                occupancy_values(past[Channel.ROAD], past[Channel.OBSERVED]),
            ),
            "mean": (
                {"road": road.mean(axis=0), "intensity": intensity.mean(axis=0)},
                occupancy_values(road.mean(axis=0)),
            ),
            "std": ({"road_std": std}, occupancy_values(2.0 * std)),
        }
        for k in range(self.shown):
            rasters[f"sample_{k}"] = ({"road": road[k], "intensity": intensity[k]}, occupancy_values(road[k]))
        self._write_proto(TF_TOPIC, frame_transform(ns, pose), ns)
        self._write_ros(ROS_TF_TOPIC, tf_message(ns, pose), ns, self.tf_schema)
        for name, (fields, values) in rasters.items():
            self._write_proto(GRID_PREFIX + name, foxglove_grid(ns, placement, fields), ns)
            self._write_ros(MAP_PREFIX + name, occupancy_grid(ns, placement, values), ns)

    def finish(self, metadata: dict[str, str]) -> None:
        self.ros.add_metadata(METADATA_NAME, metadata)
        self.ros.finish()


def predict_log(
    settings: Settings,
    log_path: str | Path,
    out_path: str | Path,
    version_or_path: str | Path | None = None,
    n_samples: int = 8,
    *,
    every_m: float = 5.0,
    shown_samples: int = 3,
    seed: int = 0,
    topic: str | None = None,
    on_progress: PredictProgress | None = None,
) -> PredictionSummary:
    """Run the promoted (or named) world model along ``log_path`` and write its predictions to ``out_path``.

    State i is sampled with seed ``seed + i``; ``shown_samples`` of the N worlds (at most N) get topics of their
    own. Raises ``FileNotFoundError`` for a missing log, :class:`InvalidArgumentsError` for bad numbers,
    ``NoModelError`` without a model and ``LogTooShortError`` when the log yields no state (nothing is written).
    """
    from perception.ingest import ingest_log
    from service.evaluation import LogTooShortError, log_ingest_config, too_short_message, training_road_labeller
    from service.serving import get_inference_config
    from service.training import resolve_model_path
    from worldmodel.inference import load_sampler

    log_path, out_path = Path(log_path), Path(out_path)
    if not log_path.is_file():
        raise FileNotFoundError(f"no such log file: {log_path}")
    if n_samples < 1:
        raise InvalidArgumentsError(f"--n must be at least 1, got {n_samples}")
    if not every_m > 0:
        raise InvalidArgumentsError(f"--every-m must be positive, got {every_m}")
    if shown_samples < 0:
        raise InvalidArgumentsError(f"--show must be 0 or more, got {shown_samples}")
    if out_path.resolve() == log_path.resolve():
        raise InvalidArgumentsError(f"--out would overwrite the input log {log_path}")
    # The model first: a bad version fails before a long ingestion, and its grid decides the states' geometry.
    model_dir, version = resolve_model_path(settings, version_or_path)  # migrates a fresh data folder first
    model = load_sampler(model_dir, get_inference_config(settings))
    if n_samples > model.max_samples:
        raise InvalidArgumentsError(f"--n must be at most {model.max_samples} for {model.version}, got {n_samples}")
    shown = min(shown_samples, n_samples)
    config, _ = log_ingest_config(settings, model.path or model_dir, model.grid_size)
    config = replace(
        config,
        stride_m=float(every_m),
        topic=topic or config.topic,
        log_name=log_path.name,
        road_labeller=training_road_labeller(settings) or config.road_labeller,
    )
    out_path.parent.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    states = 0
    frames: list[int | None] = [0, None]

    def ingest_progress(done: int, total: int | None) -> None:
        frames[:] = [done, total]
        if on_progress is not None:
            on_progress(done, total, states)

    with atomic_output(out_path) as stream:
        writer = PredictionWriter(stream, config.grid, shown)
        with ingest_log(log_path, config, on_progress=ingest_progress) as run:
            for sample in run:
                worlds = model.sample(sample.x_past, n_samples, seed=seed + states)
                writer.write_state(sample, worlds)
                states += 1
                if on_progress is not None:
                    on_progress(int(frames[0] or 0), frames[1], states)
        report = run.report
        if states == 0:
            raise LogTooShortError(too_short_message(log_path.name, report, config))
        writer.finish(
            {
                "log": log_path.name,
                "version": model.version,
                "n_samples": str(n_samples),
                "every_m": f"{every_m:g}",
                "seed": str(seed),
                "grid": json.dumps({"size": config.grid.size, "extent_m": config.grid.extent_m}),
            }
        )
    seconds = time.perf_counter() - started
    return PredictionSummary(
        log=str(log_path),
        out=str(out_path),
        version=version or model.version,
        backend=model.backend,
        backend_warning=model.backend_warning,
        n_samples=n_samples,
        shown_samples=shown,
        every_m=float(every_m),
        grid_size=config.grid.size,
        extent_m=float(config.grid.extent_m),
        labels=report.labels,
        frames_read=report.frames_read,
        path_length_m=round(float(report.path_length_m), 2),
        ingest_status=report.status,
        states=states,
        topics=writer.counts,
        bytes=out_path.stat().st_size,
        seconds=round(seconds, 3),
        states_per_s=round(states / max(seconds, 1e-9), 3),
    )
