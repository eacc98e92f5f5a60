"""The ``where_next`` section of the settings: the map of what the promoted model does not know
(``service.where_next``, ``docs/where-next.md``)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from service.settings_names import Section

# What a tile's cells are scored by (``worldmodel.uncertainty``): the entropy of the samples' mean road, or the
# mutual information between the samples (high only where they disagree).
Measure = Literal["entropy", "mutual_information"]


class WhereNextSettings(Section):
    """Where to drive next: after each promotion a background job samples the model on each log's stored states
    and ranks world tiles by ``mean_uncertainty / (1 + visits / visit_scale) * density ** density_weight``."""

    enabled: bool = Field(True, description="queue the map job after each promoted world model")
    tile_m: float = Field(10.0, gt=0, le=1000, description="side of a map tile in metres")
    visit_scale: float = Field(
        10.0,
        gt=0,
        description="how many of a log's states with their ego pose in a tile halve its score (a place already "
        "driven often counts less): score = mean unobserved-cell entropy / (1 + visits / visit_scale)",
    )
    states_per_log: int = Field(16, gt=0, le=1000, description="stored states sampled per log, evenly along it")
    samples: int = Field(8, ge=2, le=64, description="N sampled worlds per state (entropy of their mean road)")
    measure: Measure = Field(
        "entropy",
        description="per-cell uncertainty: 'entropy' of the samples' mean road (high where they disagree and where "
        "each is unsure), or 'mutual_information' (BALD: that entropy minus the mean of each sample's own, high only "
        "where the samples disagree)",
    )
    density_weight: float = Field(
        0.0,
        ge=0.0,
        le=10.0,
        allow_inf_nan=False,
        description="representativeness (information density): each log's scores are multiplied by its mean "
        "similarity to the map's other logs (cosine of their observed road cells' intensity histograms, in "
        "[0, 1]) to this power, so a log unlike the rest (an outlier) ranks below an equally uncertain typical "
        "one; 0 leaves the ranking as uncertainty alone",
    )
    batch_samples: int = Field(
        64,
        ge=1,
        le=4096,
        description="samples per model call: a log's states are sampled together, as many as fit (at least one); "
        "bounds the job's memory, as api.max_batch_size bounds a served pass",
    )
    max_logs: int = Field(1000, gt=0, description="logs mapped per job, oldest first")
    max_seconds: float = Field(
        120.0, gt=0, description="time budget of a map job: logs not reached by then are left out (map incomplete)"
    )
