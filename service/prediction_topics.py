"""The topics a prediction run publishes, and their messages encoded once for every sink.

``pwm predict`` sends the same messages to an MCAP file (``service.predict_log``) and to a Foxglove WebSocket
server (``service.live_view``). Both need, per topic, a schema (name, encoding, bytes) and a message encoding, and
per message its bytes: :func:`topic_specs` and :func:`encode` are that one copy. Foxglove messages are protobuf
objects from ``foxglove-schemas-protobuf`` serialised by protobuf itself, with the ``FileDescriptorSet`` that
``mcap-protobuf-support`` builds as their schema; ROS 2 messages are dicts serialised to CDR by ``mcap_ros2``'s
own serialiser (the one its writer uses), with their ``ros2msg`` definitions as schema.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from perception.grid import Channel, GridSpec
from perception.ingest import LocalisedFrame
from perception.sample import BevSample
from perception.world_messages import OCCUPANCY_GRID, TF_MESSAGE

TF_TOPIC = "/pwm/tf"
ROS_TF_TOPIC = "/tf"
GRID_PREFIX = "/pwm/grid/"
MAP_PREFIX = "/pwm/map/"
CLOUD_TOPIC = "/pwm/cloud"

FRAME_TRANSFORM = "foxglove.FrameTransform"
GRID = "foxglove.Grid"
POINT_CLOUD = "foxglove.PointCloud"


@dataclass(frozen=True)
class TopicSpec:
    """One topic: its message type and how it is encoded."""

    topic: str
    schema_name: str
    kind: Literal["protobuf", "ros2"]

    @property
    def message_encoding(self) -> str:
        return "protobuf" if self.kind == "protobuf" else "cdr"

    @property
    def schema_encoding(self) -> str:
        return "protobuf" if self.kind == "protobuf" else "ros2msg"

    @property
    def schema_data(self) -> bytes:
        return _schema_data(self.schema_name, self.kind)


@dataclass(frozen=True)
class EncodedMessage:
    """One message ready for any sink: its topic, log time and serialised bytes."""

    topic: str
    log_time_ns: int
    data: bytes


def grid_names(shown_samples: int) -> list[str]:
    """The rasters written per state, in topic order."""
    return ["x_past", "mean", "std", "entropy", "probability", *(f"sample_{k}" for k in range(shown_samples))]


TF_SPEC = TopicSpec(TF_TOPIC, FRAME_TRANSFORM, "protobuf")
ROS_TF_SPEC = TopicSpec(ROS_TF_TOPIC, TF_MESSAGE, "ros2")
CLOUD_SPEC = TopicSpec(CLOUD_TOPIC, POINT_CLOUD, "protobuf")


def grid_spec(name: str) -> TopicSpec:
    """``foxglove.Grid`` topic of the raster ``name``."""
    return TopicSpec(GRID_PREFIX + name, GRID, "protobuf")


def map_spec(name: str) -> TopicSpec:
    """``nav_msgs/msg/OccupancyGrid`` topic of the raster ``name``."""
    return TopicSpec(MAP_PREFIX + name, OCCUPANCY_GRID, "ros2")


def topic_specs(shown_samples: int, clouds: bool = False) -> list[TopicSpec]:
    """Every topic of a run, in the order sinks register them."""
    names = grid_names(shown_samples)
    specs = [TF_SPEC, ROS_TF_SPEC, *map(grid_spec, names), *map(map_spec, names)]
    return [*specs, CLOUD_SPEC] if clouds else specs


def topic_names(shown_samples: int, clouds: bool = False) -> list[str]:
    return [spec.topic for spec in topic_specs(shown_samples, clouds)]


def _protobuf_class(schema_name: str) -> Any:
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.Grid_pb2 import Grid
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

    return {FRAME_TRANSFORM: FrameTransform, GRID: Grid, POINT_CLOUD: PointCloud}[schema_name]


def _ros2_definition(schema_name: str) -> str:
    from perception.world_messages import OCCUPANCY_GRID_DEF, TF_MESSAGE_DEF

    return {OCCUPANCY_GRID: OCCUPANCY_GRID_DEF, TF_MESSAGE: TF_MESSAGE_DEF}[schema_name]


@cache
def _schema_data(schema_name: str, kind: str) -> bytes:
    if kind == "protobuf":
        from mcap_protobuf.schema import build_file_descriptor_set

        return bytes(build_file_descriptor_set(_protobuf_class(schema_name)).SerializeToString())
    return _ros2_definition(schema_name).encode()


@cache
def _cdr_encoder(schema_name: str) -> Callable[[Any], bytes]:
    # mcap_ros2's writer serialises through this function; calling it directly gives the same bytes without a
    # writer, which the live view has none of. mcap-ros2-support is pinned, so this private path is stable.
    from mcap_ros2._dynamic import serialize_dynamic

    encoder: Callable[[Any], bytes] = serialize_dynamic(schema_name, _ros2_definition(schema_name))[schema_name]
    return encoder


def encode(spec: TopicSpec, log_time_ns: int, message: Any) -> EncodedMessage:
    """A protobuf object (protobuf topics) or a dict (ROS 2 topics) as bytes on ``spec``'s topic."""
    if spec.kind == "protobuf":
        data = message.SerializeToString()
    else:
        data = bytes(_cdr_encoder(spec.schema_name)(message))
    return EncodedMessage(spec.topic, int(log_time_ns), data)


def state_messages(
    sample: BevSample,
    worlds: NDArray[np.float32],
    grid: GridSpec,
    shown_samples: int,
    road_temperature: float = 1.0,
) -> list[EncodedMessage]:
    """The ego transform and every grid of one state, in topic order; ``worlds`` is the model's (n, 2, H, W) and
    ``road_temperature`` the one fitted for its mean road probability (``worldmodel.calibration``)."""
    from perception.world_messages import (
        foxglove_grid,
        frame_transform,
        grid_placement,
        occupancy_grid,
        occupancy_values,
        tf_message,
    )
    from worldmodel.uncertainty import calibrated_probability, cell_uncertainty

    ns = int(sample.meta.timestamp_ns)
    pose = sample.meta.pose_xy_yaw
    placement = grid_placement(pose, grid)
    past = sample.x_past
    road, intensity = worlds[:, 0], worlds[:, 1]
    cells = cell_uncertainty(road)
    mean_road, std = cells.mean, cells.std
    probability = calibrated_probability(mean_road, road_temperature)
    rasters: dict[str, tuple[dict[str, NDArray[np.floating]], NDArray[np.int8]]] = {
        "x_past": (
            {"road": past[Channel.ROAD], "intensity": past[Channel.INTENSITY], "observed": past[Channel.OBSERVED]},
            occupancy_values(past[Channel.ROAD], past[Channel.OBSERVED]),
        ),
        "mean": ({"road": mean_road, "intensity": intensity.mean(axis=0)}, occupancy_values(mean_road)),
        # 200 x std: the widest spread a probability can have, 0.5, is 100.
        "std": ({"road_std": std}, occupancy_values(2.0 * std)),
        # Entropy in bits is already in [0, 1]: 100 at a mean of 0.5.
        "entropy": ({"road_entropy": cells.entropy}, occupancy_values(cells.entropy)),
        "probability": ({"road_probability": probability}, occupancy_values(probability)),
    }
    for k in range(shown_samples):
        rasters[f"sample_{k}"] = ({"road": road[k], "intensity": intensity[k]}, occupancy_values(road[k]))
    out = [encode(TF_SPEC, ns, frame_transform(ns, pose)), encode(ROS_TF_SPEC, ns, tf_message(ns, pose))]
    out += [encode(grid_spec(n), ns, foxglove_grid(ns, placement, f)) for n, (f, _) in rasters.items()]
    out += [encode(map_spec(n), ns, occupancy_grid(ns, placement, v)) for n, (_, v) in rasters.items()]
    return out


def cloud_message(frame: LocalisedFrame) -> EncodedMessage:
    """A localised sweep as ``foxglove.PointCloud`` on ``/pwm/cloud`` (world frame, placed by its pose)."""
    from perception.world_messages import foxglove_point_cloud

    ns = int(frame.timestamp_ns)
    return encode(CLOUD_SPEC, ns, foxglove_point_cloud(ns, frame.pose, frame.points, frame.intensity))
