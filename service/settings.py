"""Settings for every pwm process: ``PWM_*`` environment variables over an optional YAML file over defaults.

Nested sections use ``__`` in environment variables, e.g. ``PWM_PERCEPTION__VOXEL_SIZE_M=0.5``. The YAML file is
named by ``PWM_CONFIG`` (or ``--config`` on the CLI). Library packages never read settings themselves: the
service builds their objects from these values, so tests can construct them directly.

Settings are strict: an unknown key at any depth, in the YAML file or as a ``PWM_*`` environment variable, stops
:func:`load_settings` with :class:`UnknownSettingError` naming the key and the closest valid one, because a
misspelt setting that is silently ignored leaves the default in force without anyone knowing
(:mod:`service.settings_names` checks the names, :mod:`service.settings_sources` reads the YAML file).
"""

from __future__ import annotations

import os
import socket
from pathlib import Path
from typing import Any, Literal, cast

from pydantic import AliasChoices, Field, ValidationError, field_validator, model_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
)

from perception.augment import AugmentParams
from perception.frames import parse_extrinsics
from perception.geometry import DEFAULT_GEOMETRY
from perception.ingest_config import IngestConfig  # not perception.ingest: the ingestion itself stays unloaded
from service.errors import ServiceError
from service.settings_api import ApiSettings as ApiSettings  # a section of Settings, imported from here
from service.settings_names import Section, check_environment, unknown_key_error
from service.settings_names import UnknownSettingError as UnknownSettingError  # raised by load_settings
from service.settings_sources import YamlConfigSource, chosen_config_file, config_file_override
from service.settings_storage import StorageSettings as StorageSettings  # a section of Settings
from service.settings_where_next import WhereNextSettings as WhereNextSettings  # a section of Settings
from worldmodel.inference import Backend, InferenceConfig
from worldmodel.pseudo_gt_defaults import MODE_SCORE_STATES
from worldmodel.recipe import DEFAULT_RECIPE

# Defaults are defined once, in the library configs; the settings reference them (service.ingestion and
# service.training turn settings back into those configs).
_INGEST = IngestConfig()
_AUGMENT = AugmentParams()


# What can label a sample's road: the log's own per-point labels, the learned road labeller, the geometric fallback.
LABEL_SOURCES = ("labels", "learned", "geometric")


class PerceptionSettings(Section):
    """How drive logs become BEV world states."""

    # The sample geometry defaults are perception.geometry.DEFAULT_GEOMETRY, the recipe's (docs/recipe.md).
    grid_size: Literal[64, 128, 256] = Field(
        cast(Literal[64, 128, 256], DEFAULT_GEOMETRY.grid_size),  # SampleGeometry checks it is one of these
        description="BEV cells per side; must match the preset's input (64: bev64-cpu, 256: bev256-paper)",
    )
    extent_m: float = Field(DEFAULT_GEOMETRY.extent_m, gt=0, description="side of the BEV square in metres")
    past_m: float = Field(DEFAULT_GEOMETRY.past_m, gt=0, description="path length of past frames in a sample (m)")
    future_m: float = Field(DEFAULT_GEOMETRY.future_m, gt=0, description="path length of future frames in a sample (m)")
    memory_m: float = Field(
        _INGEST.memory_m,
        gt=0,
        description="cap on the past window (m of path): a sample's past spans min(past_m, memory_m); frames are "
        "kept in memory only as long as a pending sample's past or future can reach them",
    )
    stride_m: float = Field(_INGEST.stride_m, gt=0, description="minimum path between consecutive samples (m)")
    min_observed_fraction: float = Field(
        _INGEST.min_observed_fraction, ge=0, le=1, description="samples below this are dropped"
    )
    max_range_m: float = Field(_INGEST.max_range_m, gt=0, description="KISS-ICP maximum range (m)")
    min_range_m: float = Field(_INGEST.min_range_m, ge=0, description="KISS-ICP minimum range (m); removes the ego car")
    voxel_size_m: float | None = Field(
        _INGEST.voxel_size_m, gt=0, description="KISS-ICP voxel size; None = max_range / 100"
    )
    deskew: bool = Field(_INGEST.deskew, description="KISS-ICP motion compensation of clouds with per-point times")
    # Named as IngestConfig names it, so the settings build the config by name; "poses", the name docs and older
    # YAML files use (and `pwm ingest --poses`), still reads.
    odometry: Literal["kiss-icp", "log"] = Field(
        _INGEST.odometry,
        validation_alias=AliasChoices("odometry", "poses"),
        description="where the ego poses come from: KISS-ICP, or the log's own poses (YAML key also: poses)",
    )
    vehicle_frame: str = Field(
        _INGEST.vehicle_frame,
        min_length=1,
        description="frame the clouds are moved into (through the log's /tf and /tf_static) before odometry",
    )
    topic: str | None = Field(
        _INGEST.topic, min_length=1, description="point-cloud topic to read (default: the log's only one)"
    )
    pose_topic: str | None = Field(
        _INGEST.pose_topic,
        min_length=1,
        description="pose topic to read (nav_msgs/Odometry, geometry_msgs/PoseStamped, foxglove.PoseInFrame; "
        "default: the log's only one): the ego poses with poses=log, else a ground truth to compare KISS-ICP with",
    )
    extrinsics: str | None = Field(
        None,
        description="where the lidar sits on the vehicle, for logs without tf: 'x,y,z,roll,pitch,yaw' in metres "
        "and degrees (sensor frame in the vehicle frame; R = Rz(yaw) Ry(pitch) Rx(roll)); replaces the log's tf "
        "for the clouds",
    )
    max_chunk_bytes: int = Field(_INGEST.max_chunk_bytes, gt=0, description="refuse MCAP chunks inflating beyond this")
    # Named as IngestConfig names it; max_compression_ratio, its name in older YAML and env files, still reads.
    max_ratio: float = Field(
        _INGEST.max_ratio,
        gt=1,
        validation_alias=AliasChoices("max_ratio", "max_compression_ratio"),
        description="refuse MCAP chunks with a larger compression ratio (YAML key also: max_compression_ratio)",
    )
    max_log_ratio: float = Field(
        _INGEST.max_log_ratio,
        gt=1,
        description="refuse logs whose chunks together declare more than this many "
        "times the file's size (never less than one max_chunk_bytes chunk)",
    )
    # SemanticKITTI ids (perception.labels): road-like surfaces; vehicles (not-road, the "dynamic" channel);
    # people and riders, dropped because they say nothing about the static road.
    road_labels: list[int] = Field(default_factory=lambda: list(_INGEST.label_map.road))
    dynamic_labels: list[int] = Field(default_factory=lambda: list(_INGEST.label_map.dynamic))
    dropped_labels: list[int] = Field(default_factory=lambda: list(_INGEST.label_map.dropped))

    @field_validator("extrinsics")
    @classmethod
    def _extrinsics_parse(cls, value: str | None) -> str | None:
        # Checked here so a bad value stops start-up, not the first ingestion; kept as the text the user wrote, since
        # writing the parsed numbers back would round them (service.ingestion parses the text itself).
        if value is not None:
            parse_extrinsics(value)
        return value


class RoadLabellerSettings(Section):
    """The learned road labeller for logs without per-point labels (``pwm train --stage road-labeller``)."""

    mode: Literal["auto", "geometric"] = Field(
        "auto",
        description="auto: unlabelled logs use the promoted learned labeller, the geometric classifier when none "
        "is promoted yet; geometric: always the geometric classifier",
    )
    steps: int = Field(400, gt=0, description="optimiser steps per labeller training run")
    batch: int = Field(8, gt=0, description="sweeps per step")
    crop: int = Field(80, ge=16, description="side of the random training crop in feature cells (0.5 m)")
    lr: float = Field(3e-3, gt=0, description="peak learning rate (one-cycle)")
    every: int = Field(4, ge=1, description="use every N-th sweep of a labelled log (neighbours see the same cells)")
    min_gain: float = Field(
        0.5, ge=0, description="road-cell IoU points a new version must beat geometric and the promoted one by"
    )
    check_every_s: float = Field(
        60.0, ge=0, description="how often the idle worker looks whether labeller training or re-labelling is due"
    )
    seed: int = 0


class ReplaySettings(Section):
    """Capacity and sampling of the replay buffer."""

    capacity_samples: int | None = Field(None, gt=0, description="evict beyond this many samples")
    capacity_bytes: int | None = Field(None, gt=0, description="evict beyond this many blob bytes")
    eviction: Literal["fifo", "reservoir"] = "reservoir"
    val_fraction: float = Field(0.2, ge=0, lt=1, description="fraction of logs held out for validation")
    insert_batch: int = Field(
        16, gt=0, description="samples committed per transaction while ingesting (what a crash can lose at most)"
    )
    seed: int = 0


class AugmentSettings(Section):
    """Training-time augmentation of world states (perception.augment.AugmentParams); distances in metres."""

    enabled: bool = Field(True, description="augment training pairs at all")
    max_rotation_deg: float = Field(_AUGMENT.max_rotation_deg, ge=0, le=180)
    max_translation_m: float = Field(_AUGMENT.max_translation_m, ge=0, description="shift range of the world (m)")
    max_zoom: float = Field(_AUGMENT.max_zoom, ge=0, lt=1, description="scale in [1 - z, 1 + z]")
    warp_strength_m: float = Field(_AUGMENT.warp_strength_m, ge=0, description="peak smooth-warp displacement (m)")
    rot90: bool = Field(_AUGMENT.rot90, description="random multiples of 90 degrees")
    intensity: bool = Field(_AUGMENT.intensity, description="sharpen or blur, then scale, road intensity")
    max_intensity_scale: float = Field(_AUGMENT.max_intensity_scale, ge=0)


class WorldModelSettings(Section):
    """World-model training: the recipe's fields (worldmodel.recipe.DEFAULT_RECIPE holds the defaults) plus where
    it runs. The BEV geometry comes from the perception section."""

    preset: str = Field(DEFAULT_RECIPE.preset, description="architecture preset; its grid must be perception's")
    batch_size: int = Field(DEFAULT_RECIPE.batch_size, gt=0)
    steps: int = Field(DEFAULT_RECIPE.steps, gt=0, description="optimiser steps of a `pwm train` run")
    lr: float = Field(DEFAULT_RECIPE.lr.peak, gt=0, description="AdamW peak learning rate")
    warmup_fraction: float = Field(
        DEFAULT_RECIPE.lr.warmup_fraction, ge=0, le=1, description="share of a run spent warming the lr up"
    )
    max_warmup_steps: int = Field(DEFAULT_RECIPE.lr.max_warmup_steps, ge=0, description="cap on the warm-up")
    likelihood: Literal["bernoulli-logistic", "dmol"] | None = Field(
        DEFAULT_RECIPE.likelihood, description="output likelihood; None keeps the preset's"
    )
    augment: AugmentSettings = Field(default_factory=AugmentSettings)
    label_source_weights: dict[str, float] = Field(
        default_factory=lambda: {"labels": 1.0, "learned": 1.0, "geometric": 1.0},
        description="loss weight of samples by what labelled their road (the log's labels, the learned road "
        "labeller, the geometric fallback); 0 leaves that source out of training; a missing source weighs 1",
    )
    seed: int = 0
    device: str = Field("auto", description="'auto' picks CUDA when present, else CPU")
    num_threads: int | None = Field(None, gt=0, description="torch CPU threads; None = torch default")

    @field_validator("label_source_weights")
    @classmethod
    def _known_sources(cls, value: dict[str, float]) -> dict[str, float]:
        unknown = sorted(set(value) - set(LABEL_SOURCES))
        if unknown:
            raise ValueError(f"unknown label source(s) {unknown}; known: {', '.join(LABEL_SOURCES)}")
        if any(not w >= 0 for w in value.values()):
            raise ValueError("label source weights must be non-negative")
        return value


class PseudoGtSettings(Section):
    """Stage-1 (pseudo ground truth) training and regeneration."""

    structure_steps: int = Field(400, ge=0, description="structure-model optimiser steps per training run")
    texture_steps: int = Field(300, ge=0, description="texture-GAN optimiser steps per training run")
    # Half the reference code's batches, so that `pwm run`'s first model fits its time budget on a CPU-only
    # machine (figures in docs/measurements.md).
    structure_batch: int = Field(16, gt=0)
    texture_batch: int = Field(8, gt=0)
    regenerate_batch: int = Field(16, gt=0, description="x_full states filled per forward pass")
    mode_score_states: int = Field(
        MODE_SCORE_STATES, gt=0, description="holdout pairs the prior modes are scored on after structure training"
    )
    # Not the paper's values (no skips, 2e-4 / 1e-4): those barely learn within a CPU step budget (figures in
    # docs/measurements.md).
    skips: bool = Field(True, description="U-Net skips from the past encoder into the structure decoder")
    structure_lr: float = Field(1e-3, gt=0, description="structure-model learning rate")
    texture_lr: float = Field(5e-4, gt=0, description="texture generator/discriminator learning rate")
    structure_restarts: int = Field(
        1, gt=0, description="structure models trained per fresh run from successive seeds; the best on the holdout"
    )
    texture_ema: float = Field(
        0.0, ge=0, lt=1, description="moving-average rate of the texture generator's weights (0: off); it then serves"
    )
    texture_select_every: int = Field(
        0, ge=0, description="score the generator every N texture steps on the validation split; the best serves"
    )


class BaseModelSettings(Section):
    """The pretrained base models shipped in the package (``service/base_models.py``, ``docs/base-model.md``)."""

    enabled: bool = Field(
        True,
        description="register the shipped base world model, stage 1 and road labeller on an empty registry, so "
        "the service answers at once and rounds fine-tune them; off: every model trains from scratch",
    )
    path: Path | None = Field(None, description="a base-model folder instead of the one in the package")


class ThreadSettings(Section):
    """CPU thread budgets per process, so training, serving and ingestion sharing a few cores do not oversubscribe
    them (see ``service/threads.py``). None: the library's default (all cores)."""

    api: int | None = Field(1, gt=0, description="torch threads of the API's sampling thread")
    api_niceness: int = Field(
        10,
        ge=0,
        le=19,
        description="added to the nice value of the API's sampling and model-loading threads, so the event loop "
        "that answers /healthz, /readyz and uploads wins the CPU from inference (0: same priority)",
    )
    worker: int | None = Field(None, gt=0, description="torch threads of a worker's training and evaluation")
    worker_niceness: int = Field(
        10,
        ge=0,
        le=19,
        description="added to a worker process's nice value when it starts (pwm worker, pwm run's worker child): "
        "on a host it shares with the API, training yields the CPU to the API's event loop and probes; alone on a "
        "host it changes nothing (0: same priority)",
    )
    ingestion: int | None = Field(
        1, gt=0, description="KISS-ICP threads of an ingestion (IngestConfig.icp_threads); only 1 is reproducible"
    )
    passive_wait: bool = Field(
        True,
        description="OpenMP threads sleep instead of spinning when idle (OMP_WAIT_POLICY=PASSIVE, GOMP_SPINCOUNT=0)"
        " in every pwm command and the processes it spawns; a spinning barrier steals another process's core",
    )


class InferenceSettings(Section):
    """How served and sampled world models run (the API's sampler, ``pwm sample``)."""

    backend: Backend = Field(
        InferenceConfig.backend,
        description="onnxruntime: the sampling graph exported to ONNX (cached next to the checkpoint) and run by "
        "ONNX Runtime, checked against PyTorch before it serves (the default: it sampled faster in "
        "benchmarks/bench_worldmodel.py, docs/inference-backend.md); pytorch: the network itself. A model that "
        "cannot be exported serves through PyTorch, with a warning in the log and in GET /v1/models",
    )


class SchedulerSettings(Section):
    """Continual-learning policy."""

    min_new_samples: int = Field(64, gt=0, description="fine-tune once this many new samples arrived")
    max_wait_minutes: float = Field(30.0, gt=0, description="or this long passed with any new data")
    new_fraction: float = Field(0.5, ge=0, le=1, description="share of new samples in a replay batch")
    strategy: str = Field("uniform", description="replay sampling strategy for old samples")
    steps_per_round: int = Field(200, gt=0)
    promotion_margin: float = Field(
        0.01,
        ge=0,
        description="allowed road-IoU drop (fraction: 0.01 = 1 point) below the best promoted model, re-scored on "
        "the same validation states, before a candidate is rejected",
    )
    priority_beta_start: float = Field(
        0.4,
        ge=0,
        le=1,
        description="strategy 'prioritized': importance-sampling exponent at a round's first step, annealed "
        "linearly to 1 at its last (weights (n P(i))^-beta / max, applied per sample in the loss)",
    )
    idle_training: bool = Field(
        True, description="with no new data, keep fine-tuning the promoted model on the whole buffer until a plateau"
    )
    plateau_rounds: int = Field(3, gt=0, description="idle rounds over which the best validation IoU must rise")
    plateau_min_gain: float = Field(
        0.5, ge=0, description="IoU points the best promoted model must gain over plateau_rounds idle rounds"
    )
    lease_s: float = Field(60.0, gt=0, description="job lease; a silent worker loses its job after this")
    heartbeat_s: float = Field(10.0, gt=0, description="how often a worker renews its lease and reports progress")
    poll_s: float = Field(2.0, gt=0, description="how often an idle worker looks for jobs and runs the policy")
    worker_heartbeat_file: Path | None = Field(
        None,
        description="file a worker touches while alive, read by `pwm worker --check` (the container health "
        "check); None: <data_dir>/workers/<hostname>.alive, one per container even on a shared data volume",
    )
    stage1_steps_per_round: int = Field(50, gt=0, description="stage-1 (pseudo-GT) fine-tune steps per round")
    checkpoint_every: int = Field(50, gt=0, description="training steps between resumable checkpoints")
    eval_samples: int = Field(8, gt=0, le=64, description="N sampled worlds per validation state")
    eval_max_states: int = Field(64, gt=0, description="validation states scored per evaluation (fixed, by id)")
    bootstrap_logs: int = Field(3, ge=0, description="simulated logs `pwm run` creates on an empty buffer")
    bootstrap_duration_s: float = Field(30.0, gt=0, description="length of each bootstrap log in seconds")
    bootstrap_world_m: float | None = Field(
        None, ge=200, le=2000, description="side of each bootstrap drive's simulated world (m); None: the simulator's"
    )
    bootstrap_steps: int = Field(300, gt=0, description="HVAE steps of the first round (no parent model)")
    enabled: bool = Field(True, description="run the continual-learning policy in workers")


class RetentionSettings(Section):
    """What the data folder and the bucket keep of finished training, so a long-running service's disk use stays
    bounded (``service.retention``): each round otherwise leaves its run folder (every resumable checkpoint, with
    optimizer state) and a published version, locally and in the bucket."""

    enabled: bool = Field(True, description="remove finished runs and prune old versions after each evaluation")
    keep_versions: int = Field(
        3,
        ge=0,
        description="retired or rejected versions of each kind kept besides the promoted one, the shipped base, "
        "the best promoted one and any a queued or running job names; older ones are pruned (the registry row "
        "stays, marked pruned)",
    )


class SettingConflictError(ServiceError, ValueError):
    """Settings each valid alone that together would leave the service unable to do its job."""


def _check_promotion_possible(settings: Settings) -> None:
    # Rounds are promoted only once scored on the validation split, and replay.val_fraction 0 holds no log out for
    # it, so workers would train round after round that is never promoted. 0 stays possible with the policy off,
    # for offline use where every drive trains (benchmarks/bench_forgetting.py).
    if settings.replay.val_fraction == 0 and settings.scheduler.enabled:
        raise SettingConflictError(
            "replay.val_fraction 0 holds no log out for validation, and a world model is never promoted without a "
            "validation score, so no continual-learning round would ever be promoted; set it above 0 (or "
            "scheduler.enabled false)"
        )


class Settings(BaseSettings):
    """All of pwm's settings. Build with :func:`load_settings`, never at import time."""

    model_config = SettingsConfigDict(env_prefix="PWM_", env_nested_delimiter="__", extra="forbid")

    data_dir: Path = Field(Path("./var"), description="database file, blobs, uploads and checkpoints")
    database_url: str | None = Field(None, description="SQLAlchemy URL; default SQLite in data_dir")
    log_level: str = "INFO"
    upload_part_grace_s: float = Field(
        3600.0,
        gt=0,
        description="an upload's .part file untouched this long is abandoned: removed on start and by "
        "`pwm replay vacuum` (younger ones may belong to an upload in progress)",
    )
    perception: PerceptionSettings = Field(default_factory=PerceptionSettings)
    replay: ReplaySettings = Field(default_factory=ReplaySettings)
    road_labeller: RoadLabellerSettings = Field(default_factory=RoadLabellerSettings)
    worldmodel: WorldModelSettings = Field(default_factory=WorldModelSettings)
    pseudo_gt: PseudoGtSettings = Field(default_factory=PseudoGtSettings)
    api: ApiSettings = Field(default_factory=ApiSettings)
    inference: InferenceSettings = Field(default_factory=InferenceSettings)
    scheduler: SchedulerSettings = Field(default_factory=SchedulerSettings)
    threads: ThreadSettings = Field(default_factory=ThreadSettings)
    base_models: BaseModelSettings = Field(default_factory=BaseModelSettings)
    where_next: WhereNextSettings = Field(default_factory=WhereNextSettings)
    storage: StorageSettings = Field(default_factory=StorageSettings)
    retention: RetentionSettings = Field(default_factory=RetentionSettings)

    @model_validator(mode="after")
    def _short_api_key(self) -> Settings:
        # PWM_API_KEY (the documented name) stands for PWM_API__API_KEY when that one is not given.
        if self.api.api_key is None and os.environ.get("PWM_API_KEY"):
            self.api = self.api.model_copy(update={"api_key": os.environ["PWM_API_KEY"]})
        return self

    @field_validator("log_level")
    @classmethod
    def _known_level(cls, value: str) -> str:
        upper = value.upper()
        if upper not in {"DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"}:
            raise ValueError(f"unknown log level {value!r}")
        return upper

    @property
    def resolved_database_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'pwm.db').resolve()}"

    @property
    def blob_dir(self) -> Path:
        return self.data_dir / "blobs"

    @property
    def upload_dir(self) -> Path:
        return self.data_dir / "uploads"

    @property
    def checkpoint_dir(self) -> Path:
        return self.data_dir / "checkpoints"

    @property
    def worker_heartbeat_file(self) -> Path:
        chosen = self.scheduler.worker_heartbeat_file
        return chosen if chosen is not None else self.data_dir / "workers" / f"{socket.gethostname()}.alive"

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        yaml_source = YamlConfigSource(settings_cls, chosen_config_file())
        return (init_settings, env_settings, yaml_source)


def load_settings(config_file: Path | None = None, **overrides: Any) -> Settings:
    """Build settings from the environment, the optional YAML file and explicit overrides (highest).

    Raises :class:`UnknownSettingError` for a key that names no setting, wherever it comes from, and
    :class:`SettingConflictError` for settings under which the service could never promote a model."""
    check_environment(os.environ, Settings)
    token = config_file_override.set(config_file)
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        unknown = unknown_key_error(exc, Settings, chosen_config_file())
        if unknown is not None:
            raise unknown from None
        raise
    finally:
        config_file_override.reset(token)
    _check_promotion_possible(settings)
    return settings
