"""Settings for every pwm process: ``PWM_*`` environment variables over an optional YAML file over defaults.

Nested sections use ``__`` in environment variables, e.g. ``PWM_PERCEPTION__VOXEL_SIZE=0.5``. The YAML file is
named by ``PWM_CONFIG`` (or ``--config`` on the CLI). Library packages never read settings themselves: the
service builds their objects from these values, so tests can construct them directly.
"""

from __future__ import annotations

import os
from contextvars import ContextVar
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, Field, field_validator, model_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
)

# SemanticKITTI ids (https://www.semantic-kitti.org/dataset.html). Road-like surfaces a car may drive on.
DEFAULT_ROAD_LABELS: list[int] = [40, 44, 60]
# Vehicles, parked or moving: not-road, and the "dynamic" channel.
DEFAULT_DYNAMIC_LABELS: list[int] = [10, 13, 18, 20, 252, 253, 254, 255, 256, 257, 258, 259]
# People and riders are dropped: they say nothing about the static road.
DEFAULT_DROPPED_LABELS: list[int] = [0, 1, 11, 15, 30, 31, 32]


class PerceptionSettings(BaseModel):
    """How drive logs become BEV world states."""

    grid_size: Literal[64, 128, 256] = Field(
        64, description="BEV cells per side; 64 matches the CPU preset bev64-cpu, 256 the paper (bev256-paper)"
    )
    extent_m: float = Field(80.0, gt=0, description="side of the BEV square in metres")
    past_m: float = Field(80.0, gt=0, description="path length of past frames in a sample (m)")
    future_m: float = Field(80.0, gt=0, description="path length of future frames in a sample (m)")
    memory_m: float = Field(200.0, gt=0, description="path length kept in the accumulation memory (m)")
    stride_m: float = Field(1.0, gt=0, description="minimum path between consecutive samples (m)")
    min_observed_fraction: float = Field(0.01, ge=0, le=1, description="samples below this are dropped")
    max_range_m: float = Field(100.0, gt=0, description="KISS-ICP maximum range (m)")
    min_range_m: float = Field(2.0, ge=0, description="KISS-ICP minimum range (m); removes the ego car")
    voxel_size_m: float | None = Field(None, gt=0, description="KISS-ICP voxel size; None = max_range / 100")
    deskew: bool = Field(False, description="KISS-ICP motion compensation (needs per-point timestamps)")
    poses: Literal["kiss-icp", "log"] = Field("kiss-icp", description="where the ego poses come from")
    max_chunk_bytes: int = Field(512 * 2**20, gt=0, description="refuse MCAP chunks inflating beyond this")
    max_compression_ratio: float = Field(1000.0, gt=1, description="refuse chunks with a larger ratio")
    road_labels: list[int] = Field(default_factory=lambda: list(DEFAULT_ROAD_LABELS))
    dynamic_labels: list[int] = Field(default_factory=lambda: list(DEFAULT_DYNAMIC_LABELS))
    dropped_labels: list[int] = Field(default_factory=lambda: list(DEFAULT_DROPPED_LABELS))


class ReplaySettings(BaseModel):
    """Capacity and sampling of the replay buffer."""

    capacity_samples: int | None = Field(None, gt=0, description="evict beyond this many samples")
    capacity_bytes: int | None = Field(None, gt=0, description="evict beyond this many blob bytes")
    eviction: Literal["fifo", "reservoir"] = "reservoir"
    val_fraction: float = Field(0.2, ge=0, lt=1, description="fraction of logs held out for validation")
    insert_batch: int = Field(
        16, gt=0, description="samples committed per transaction while ingesting (what a crash can lose at most)"
    )
    seed: int = 0


class WorldModelSettings(BaseModel):
    """World-model training defaults."""

    preset: str = Field("bev64-cpu", description="architecture preset")
    batch_size: int = Field(8, gt=0)
    steps: int = Field(300, gt=0, description="optimiser steps per training run")
    lr: float = Field(
        2e-3, gt=0, description="AdamW peak learning rate (2e-3 measured best for bev64-cpu on CPU budgets)"
    )
    seed: int = 0
    device: str = Field("auto", description="'auto' picks CUDA when present, else CPU")
    num_threads: int | None = Field(None, gt=0, description="torch CPU threads; None = torch default")


class PseudoGtSettings(BaseModel):
    """Stage-1 (pseudo ground truth) training and regeneration."""

    structure_steps: int = Field(400, ge=0, description="structure-model optimiser steps per training run")
    texture_steps: int = Field(300, ge=0, description="texture-GAN optimiser steps per training run")
    # Half the reference code's batches: on two CPU cores a 64² structure step at 32 took ~3 s, which would have
    # put the first model of `pwm run` past its 15-minute budget.
    structure_batch: int = Field(16, gt=0)
    texture_batch: int = Field(8, gt=0)
    regenerate_batch: int = Field(16, gt=0, description="x_full states filled per forward pass")
    # Not the paper's values (no skips, 2e-4 / 1e-4): those barely learn within a CPU step budget. Measured on
    # simulated drives: structure loss 0.18 instead of 0.45 after 200 steps, x_star IoU on holes 2.4x closing's.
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


class ApiSettings(BaseModel):
    """The HTTP front door."""

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    api_key: str | None = Field(None, description="when set, mutating calls need it")
    max_samples_per_request: int = Field(64, gt=0)
    max_upload_bytes: int = Field(2 * 2**30, gt=0, description="413 above this")
    max_batch_size: int = Field(64, gt=0, description="samples merged into one forward pass")
    max_batch_wait_ms: float = Field(5.0, ge=0, description="how long a request waits for others to merge")
    model_poll_s: float = Field(2.0, gt=0, description="how often the server looks for a promoted model")


class SchedulerSettings(BaseModel):
    """Continual-learning policy."""

    min_new_samples: int = Field(64, gt=0, description="fine-tune once this many new samples arrived")
    max_wait_minutes: float = Field(30.0, gt=0, description="or this long passed with any new data")
    new_fraction: float = Field(0.5, ge=0, le=1, description="share of new samples in a replay batch")
    strategy: str = Field("uniform", description="replay sampling strategy for old samples")
    steps_per_round: int = Field(200, gt=0)
    promotion_margin: float = Field(0.01, ge=0, description="allowed IoU drop before a candidate is rejected")
    lease_s: float = Field(60.0, gt=0, description="job lease; a silent worker loses its job after this")
    heartbeat_s: float = Field(10.0, gt=0, description="how often a worker renews its lease and reports progress")
    poll_s: float = Field(2.0, gt=0, description="how often an idle worker looks for jobs and runs the policy")
    stage1_steps_per_round: int = Field(50, gt=0, description="stage-1 (pseudo-GT) fine-tune steps per round")
    checkpoint_every: int = Field(50, gt=0, description="training steps between resumable checkpoints")
    eval_samples: int = Field(8, gt=0, le=64, description="N sampled worlds per validation state")
    eval_max_states: int = Field(64, gt=0, description="validation states scored per evaluation (fixed, by id)")
    bootstrap_logs: int = Field(3, ge=0, description="simulated logs `pwm run` creates on an empty buffer")
    bootstrap_duration_s: float = Field(30.0, gt=0, description="length of each bootstrap log in seconds")
    bootstrap_steps: int = Field(300, gt=0, description="HVAE steps of the first round (no parent model)")
    enabled: bool = Field(True, description="run the continual-learning policy in workers")


# The config file named on the command line; outranks PWM_CONFIG, ranks below environment variables.
_config_file: ContextVar[Path | None] = ContextVar("pwm_config_file", default=None)


class YamlConfigSource(PydanticBaseSettingsSource):
    """Reads the optional YAML config file named by ``PWM_CONFIG``."""

    def __init__(self, settings_cls: type[BaseSettings], path: Path | None) -> None:
        super().__init__(settings_cls)
        self._data: dict[str, Any] = {}
        if path is not None:
            loaded = yaml.safe_load(path.read_text()) or {}
            if not isinstance(loaded, dict):
                raise ValueError(f"config file {path} must hold a mapping, got {type(loaded).__name__}")
            self._data = loaded

    def get_field_value(self, field: Any, field_name: str) -> tuple[Any, str, bool]:
        return self._data.get(field_name), field_name, False

    def __call__(self) -> dict[str, Any]:
        return dict(self._data)


class Settings(BaseSettings):
    """All of pwm's settings. Build with :func:`load_settings`, never at import time."""

    model_config = SettingsConfigDict(env_prefix="PWM_", env_nested_delimiter="__", extra="forbid")

    data_dir: Path = Field(Path("./var"), description="database file, blobs, uploads and checkpoints")
    database_url: str | None = Field(None, description="SQLAlchemy URL; default SQLite in data_dir")
    log_level: str = "INFO"
    perception: PerceptionSettings = Field(default_factory=PerceptionSettings)
    replay: ReplaySettings = Field(default_factory=ReplaySettings)
    worldmodel: WorldModelSettings = Field(default_factory=WorldModelSettings)
    pseudo_gt: PseudoGtSettings = Field(default_factory=PseudoGtSettings)
    api: ApiSettings = Field(default_factory=ApiSettings)
    scheduler: SchedulerSettings = Field(default_factory=SchedulerSettings)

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

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        config = _config_file.get() or (Path(os.environ["PWM_CONFIG"]) if os.environ.get("PWM_CONFIG") else None)
        yaml_source = YamlConfigSource(settings_cls, config)
        return (init_settings, env_settings, yaml_source)


def load_settings(config_file: Path | None = None, **overrides: Any) -> Settings:
    """Build settings from the environment, the optional YAML file and explicit overrides (highest)."""
    token = _config_file.set(config_file)
    try:
        return Settings(**overrides)
    finally:
        _config_file.reset(token)
