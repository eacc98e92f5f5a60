"""What an ingestion is told: ``IngestConfig``, every knob of ``perception.ingest``, with the recipe's defaults."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from perception.bev import BevParams
from perception.frames import DEFAULT_VEHICLE_FRAME, Extrinsics
from perception.geometry import DEFAULT_GEOMETRY, SampleGeometry
from perception.grid import GridSpec
from perception.ground import GroundRules
from perception.labels import LabelMap
from perception.odometry import OdometryName
from perception.reader import DEFAULT_MAX_CHUNK_BYTES, DEFAULT_MAX_LOG_RATIO, DEFAULT_MAX_RATIO
from perception.road_features import RoadLabeller


@dataclass(frozen=True)
class IngestConfig:
    """Everything ingestion needs; the service builds it from ``Settings.perception``
    (``service.ingestion.get_ingest_config``). The geometry defaults are ``perception.geometry.DEFAULT_GEOMETRY``,
    the world-model recipe's."""

    grid: GridSpec = field(default_factory=lambda: DEFAULT_GEOMETRY.grid)
    past_m: float = DEFAULT_GEOMETRY.past_m
    future_m: float = DEFAULT_GEOMETRY.future_m
    memory_m: float = 200.0  # the past window never reaches further back than this
    stride_m: float = 1.0
    min_observed_fraction: float = 0.01
    odometry: OdometryName = "kiss-icp"
    max_range_m: float = 100.0
    min_range_m: float = 2.0  # also removes ego-vehicle returns from the BEV
    voxel_size_m: float | None = None
    deskew: bool = True  # KISS-ICP motion compensation; acts only on clouds with per-point times
    # KISS-ICP's threads; 0 = its automatic choice. Only 1 gives byte-identical samples run after run: with more,
    # its parallel reductions sum in a varying order, the poses differ in their last bits and so do the states.
    icp_threads: int = 1
    label_map: LabelMap = field(default_factory=LabelMap)
    ground_rules: GroundRules = field(default_factory=GroundRules)
    # Labels clouds that carry none (a learned labeller); None: the geometric classifier, the last resort.
    road_labeller: RoadLabeller | None = None
    # False: label every cloud as if it had no labels, so a labelled drive can also be scored against the labels
    # pwm's own pipeline would give it (``pwm evaluate --log`` reports both side by side).
    use_log_labels: bool = True
    bev: BevParams = field(default_factory=BevParams)
    topic: str | None = None  # the point-cloud topic; None: the log's only one
    # The pose topic (the log's poses, or with KISS-ICP a ground truth to compare); None: the log's only one.
    pose_topic: str | None = None
    # Where the lidar sits on the vehicle, for a log without tf: replaces the log's tf for the clouds.
    extrinsics: Extrinsics | None = None
    # Clouds are moved from their header.frame_id into this frame through the log's /tf and /tf_static.
    vehicle_frame: str = DEFAULT_VEHICLE_FRAME
    max_chunk_bytes: int = DEFAULT_MAX_CHUNK_BYTES
    max_ratio: float = DEFAULT_MAX_RATIO
    max_log_ratio: float = DEFAULT_MAX_LOG_RATIO  # all chunks' declared bytes over the file size
    min_points: int = 50  # frames with fewer usable points are skipped
    # A frame closer than this to the last accumulated one adds nothing new (the car stands still): it is not
    # accumulated, so a long stop neither inflates the counts nor grows the memory (windows are by path).
    min_step_m: float = 0.05
    max_abs_coord_m: float = 1000.0  # sensor-frame coordinates beyond this are absurd
    skip_sample_frames: frozenset[int] = frozenset()  # present frames already stored: not rasterised again
    log_name: str | None = None

    def __post_init__(self) -> None:
        # future_m 0 makes each state as soon as its past is driven (its x_full is then its x_past): for predicting
        # along a drive, never for training samples (the settings require a positive future).
        if not (self.past_m > 0 and self.future_m >= 0 and self.memory_m > 0 and self.stride_m > 0):
            raise ValueError("past_m, memory_m and stride_m must be positive, future_m 0 or more")

    def with_skips(self, frames: frozenset[int]) -> IngestConfig:
        return replace(self, skip_sample_frames=frames)

    @property
    def geometry(self) -> SampleGeometry:
        """The geometry of the samples this config makes: its grid, and a past window capped at ``memory_m``
        (recorded with each ingested log; training checks it). A config without a future window (``pwm
        predict``) has no sample geometry: ``SampleGeometry`` refuses ``future_m`` 0."""
        return SampleGeometry(self.grid.size, self.grid.extent_m, min(self.past_m, self.memory_m), self.future_m)

    @property
    def min_path_m(self) -> float:
        """The path a log must cover to make one sample: its (memory-capped) past window, then its future."""
        return min(self.past_m, self.memory_m) + self.future_m
