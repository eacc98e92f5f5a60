"""Request and response bodies of the v1 API. Every field says its unit and range; requests forbid unknown
fields, so a typo is a 422 rather than a silently ignored option, and are strict: no coercion (``"n": "3"``,
``"n": true`` or ``"keep_observed": "yes"`` is a 422, not 3 samples, 1 sample or true)."""

from __future__ import annotations

import datetime as dt
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, create_model

from api.npy import encode_b64_npy
from service.job_payloads import JobProgress

SEED_MAX = 2**63 - 1
TEMPERATURE_MAX = 10.0
# A real (but tiny, 1 x 4 x 4, all unseen) array, so the documented example decodes.
_B64_EXAMPLE = encode_b64_npy(np.full((1, 4, 4), 0.5, dtype=np.float16))
_B64_CHANNEL_EXAMPLE = encode_b64_npy(np.full((4, 4), 0.5, dtype=np.float16))


class RequestBody(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


# -- sampling ---------------------------------------------------------------------------------------------------


class NamedChannels(RequestBody):
    """The partial state as separate (H, W) channels, each a base64 ``.npy`` array."""

    road: str = Field(
        description=(
            "base64 .npy (H, W) of road probability in [0, 1]; 0.5 or NaN marks an unseen cell. "
            "H = W = the served model's grid size (see GET /v1/models/current)."
        ),
        examples=[_B64_CHANNEL_EXAMPLE],
        max_length=8_000_000,
    )
    intensity: str | None = Field(
        None,
        description="base64 .npy (H, W) of squashed lidar intensity in [0, 1]; default 0 everywhere",
        max_length=8_000_000,
    )
    observed: str | None = Field(
        None,
        description=(
            "base64 .npy (H, W) mask, 1 where any lidar point fell (>= 0.5 counts as observed). When absent a "
            "cell is observed where road is neither NaN nor exactly 0.5."
        ),
        max_length=8_000_000,
    )


class SampleRequestBase(RequestBody):
    """A partial bird's-eye-view state in, N sampled complete worlds out."""

    state: str | NamedChannels = Field(
        description=(
            "the partial state: one base64 .npy (C, H, W) array with C = 1 (road), 2 (road, intensity), "
            "3 (road, intensity, observed) or 6 (the full perception layout), or named channels. Values are in "
            "probability space [0, 1]; road 0.5 or NaN means unseen."
        ),
        examples=[_B64_EXAMPLE],
    )
    temperature: float = Field(
        1.0,
        gt=0,
        le=TEMPERATURE_MAX,
        description="sampling temperature (unitless, > 0 and <= 10): below 1 less diverse, above 1 more",
        examples=[1.0],
    )
    seed: int | None = Field(
        None,
        ge=0,
        le=SEED_MAX,
        description="random seed (0 to 2^63-1) for reproducible samples; omitted: a fresh one, echoed back",
        examples=[7],
    )
    keep_observed: bool = Field(
        False, description="copy the observed cells of the input into every sample", examples=[False]
    )
    uncertainty: bool = Field(
        False,
        description=(
            "also return, per cell, the std of the samples' road, the entropy (bits) of their mean road "
            "probability and that mean after the model's fitted temperature (fields std, entropy, "
            "road_probability; JSON answers only)"
        ),
        examples=[False],
    )


def sample_request_model(max_samples: int) -> type[SampleRequestBase]:
    """The request model with ``n`` bounded by the configured cap (so the OpenAPI range is the real one)."""
    model: type[SampleRequestBase] = create_model(
        "SampleRequest",
        __base__=SampleRequestBase,
        n=(
            int,
            Field(
                min(8, max_samples),
                ge=1,
                le=max_samples,
                description=f"number of sampled worlds, 1 to {max_samples}",
                examples=[min(8, max_samples)],
            ),
        ),
    )
    return model


def _uncertainty_map(what: str) -> Any:
    """The field of one of the uncertainty maps a sample response carries when asked (uncertainty=true)."""
    return Field(None, description=f"uncertainty=true only: base64 .npy float16 (H, W), {what}")


class SampleResponse(BaseModel):
    model_version: str = Field(description="world-model version that produced these samples", examples=["wm-3"])
    shape: list[int] = Field(
        description="shape of the samples array: (n, 2, H, W); channel 0 road probability, 1 intensity",
        examples=[[8, 2, 64, 64]],
    )
    dtype: Literal["float16"] = Field("float16", description="element type of the samples array")
    samples: str = Field(description="base64 .npy float16 array of the sampled worlds, values in [0, 1]")
    seed: int = Field(description="the seed used (the one sent, or the one drawn)", examples=[7])
    elapsed_ms: float = Field(description="server time for this request in milliseconds", ge=0, examples=[42.0])
    batch_samples: int = Field(description="samples in the merged forward pass this request rode in", ge=1)
    # The uncertainty outputs: present only when the request asked for them (uncertainty=true).
    std: str | None = _uncertainty_map("std of the samples' road probability (0 where all samples agree, at most 0.5)")
    entropy: str | None = _uncertainty_map(
        "binary entropy in bits of the samples' mean road probability (0 where they agree on 0 or 1, 1 at 0.5)"
    )
    road_probability: str | None = _uncertainty_map(
        "the samples' mean road probability after the temperature fitted for the served model on held-out drives "
        "(docs/uncertainty.md)"
    )
    road_temperature: float | None = Field(
        None,
        description="uncertainty=true only: that temperature (1.0: none fitted for this model, the mean as is)",
        gt=0,
    )


# -- logs -------------------------------------------------------------------------------------------------------


class UploadAccepted(BaseModel):
    log_id: int = Field(description="id of the drive log (the same for the same bytes)", examples=[3])
    job_id: int = Field(description="id of its ingestion job", examples=[11])
    sha256: str = Field(description="sha256 of the uploaded bytes, hex", examples=["9f86d08188..."])
    size_bytes: int = Field(description="size of the upload in bytes", ge=0)
    duplicate: bool = Field(description="true when these bytes had been uploaded before (nothing new queued)")
    status_url: str = Field(description="where to follow the ingestion", examples=["/v1/logs/3"])


class LogOut(BaseModel):
    id: int = Field(description="log id")
    sha256: str = Field(description="sha256 of the log's bytes, hex")
    original_name: str = Field(description="client file name, metadata only")
    size_bytes: int = Field(description="size in bytes", ge=0)
    status: str = Field(
        description="queued | ingesting | ok | partial | too_short (read, but its path is shorter than one sample "
        "needs; error says by how much) | refused (no usable point cloud; error says why) | failed",
        examples=["queued"],
    )
    split: str = Field(description="train | val: the split every sample of this log belongs to")
    progress: float = Field(description="ingestion progress, 0 to 1", ge=0, le=1)
    frames: int = Field(description="lidar frames read", ge=0)
    frames_skipped: int = Field(description="frames skipped (unreadable, odometry failures...)", ge=0)
    samples: int = Field(description="BEV samples added to the replay buffer", ge=0)
    path_length_m: float = Field(description="driven path length in metres", ge=0)
    error: str | None = Field(description="why ingestion failed or stopped early, if it did")
    created_at: dt.datetime | None = Field(description="upload time (UTC)")
    updated_at: dt.datetime | None = Field(description="last change (UTC)")
    job_id: int | None = Field(description="newest ingestion job of this log")
    job_status: str | None = Field(description="queued | running | done | failed")
    job_progress: JobProgress = Field(
        description="the ingestion worker's last progress report (stage, frames, frames_total, elapsed_s, eta_s)"
    )
    world: str | None = Field(
        None, description="source: the simulator's world style for a simulated drive, None for an uploaded log"
    )


class LogList(BaseModel):
    items: list[LogOut] = Field(description="logs in the requested order (newest first by default)")
    total: int = Field(description="number of logs in the buffer (with the requested status, if one was)", ge=0)


# -- replay buffer browsing -------------------------------------------------------------------------------------


class StoredStateOut(BaseModel):
    id: int = Field(description="sample id (GET /v1/replay/states/{id} returns its arrays)")
    log_id: int = Field(description="the drive log it was cut from")
    log_name: str = Field(description="that log's client file name")
    split: str = Field(description="train | val")
    frame_index: int = Field(description="lidar frame of the log the sample is centred on", ge=0)
    observed_past: float = Field(description="share of cells x_past observed, 0 to 1", ge=0, le=1)
    observed_full: float = Field(description="share of cells x_full observed, 0 to 1", ge=0, le=1)
    has_x_star: bool = Field(description="whether pseudo ground truth (x_star) is stored for it")


class StoredStateList(BaseModel):
    items: list[StoredStateOut] = Field(description="states in insertion order, oldest first")
    total: int = Field(description="states of this split in the buffer", ge=0)


class TimelinePointOut(BaseModel):
    at: dt.datetime = Field(description="log registration time (UTC) this point is taken at")
    logs: int = Field(description="logs registered up to then", ge=0)
    samples: int = Field(description="samples those logs hold in the buffer now", ge=0)


class Timeline(BaseModel):
    points: list[TimelinePointOut] = Field(description="cumulative growth of the buffer, oldest first")


# -- learning curves --------------------------------------------------------------------------------------------


class LossCurve(BaseModel):
    version: str = Field(description="world-model version", examples=["wm-3"])
    steps: list[int] = Field(description="optimiser step of each point (the last step of its bucket)")
    losses: list[float] = Field(
        description="training loss in nats per cell at those steps: the mean over each bucket of steps, so a "
        "long history is thinned to at most 'points' values"
    )
    total_steps: int = Field(description="steps in the checkpoint's history (lineage included)", ge=0)


# -- models -----------------------------------------------------------------------------------------------------


class ModelOut(BaseModel):
    kind: str = Field(description="world-model | pseudo-gt", examples=["world-model"])
    version: str = Field(description="version name", examples=["wm-3"])
    parent: str | None = Field(description="version it was fine-tuned from")
    preset: str = Field(description="architecture preset", examples=["bev64-cpu"])
    status: str = Field(
        description="candidate | promoted | rejected | retired | quarantined (its stored copy failed its sha256; "
        "'quarantined' in metrics says why, and 'restored' on the version promoted in its place)"
    )
    metrics: dict[str, Any] = Field(
        description="what training and evaluation recorded. World models: 'train' (steps, final_loss in nats per "
        "cell, skipped_updates, steps_per_s) and, once a round evaluated them, 'eval' (its 'gate' figures such as "
        "'mean_unobserved@8' and its Table 3 'table' are road IoU in percent, 0 to 100; 'decision', 'reason'). "
        "Stage-1 models: their final losses, steps and seconds",
        examples=[{"train": {"steps": 300, "final_loss": 0.41}, "eval": {"gate": {"mean_unobserved@8": 61.3}}}],
    )
    created_at: dt.datetime | None = Field(description="registration time (UTC)")
    promoted_at: dt.datetime | None = Field(description="last promotion time (UTC)")
    base: bool = Field(
        False,
        description="the pretrained base version shipped in the package (registered on an empty registry; its "
        "held-out scores are in metrics.base)",
    )
    backend_warning: str | None = Field(
        None,
        description="the version this server holds only: why it samples through PyTorch rather than the "
        "configured inference backend (it serves all the same)",
    )


class ModelList(BaseModel):
    items: list[ModelOut] = Field(description="versions, newest first")


class ServedModel(BaseModel):
    version: str | None = Field(description="version this server answers with now")
    preset: str | None = Field(description="its preset")
    grid_size: int | None = Field(description="cells per side of the states it accepts", examples=[64])
    loaded_at: dt.datetime | None = Field(description="when it was loaded (UTC)")
    swaps: int = Field(description="models loaded since the server started", ge=0)
    last_error: str | None = Field(description="last failed load (the previous model kept serving)")
    backend: str | None = Field(None, description="inference backend it samples with: pytorch | onnxruntime")
    backend_warning: str | None = Field(
        None, description="why that is not the configured backend (an export that failed); it serves all the same"
    )


class CurrentModel(BaseModel):
    promoted: ModelOut | None = Field(description="the promoted world model in the registry")
    served: ServedModel = Field(description="what this server process holds (catches up within a poll period)")


# -- training ---------------------------------------------------------------------------------------------------


class TrainingJob(BaseModel):
    job_id: int = Field(description="job id")
    kind: str = Field(description="the round's step: pseudo-gt (stage 1 + x_star), fine-tune (HVAE) or evaluate")
    stage: str | None = Field(None, description="what the job is doing now, as it last reported")
    status: str = Field(description="queued | running | done | failed")
    reason: str | None = Field(
        description="why its round started: manual, new samples, a timer, or an idle round (no new data) and its "
        "progress, e.g. 'idle round 4: improving (+1.2 IoU over the last 3 rounds)'"
    )
    round: int | None = Field(description="continual-learning round")
    step: int | None = Field(description="optimiser step reached", ge=0)
    steps: int | None = Field(description="steps planned for this round", ge=0)
    losses: dict[str, float] = Field(description="latest losses by name (nats per cell)")
    eta_s: float | None = Field(description="estimated seconds to the end of the round", ge=0)
    last_evaluation: dict[str, Any] | None = Field(description="last evaluation of a candidate")
    error: str | None = Field(description="why it failed")
    worker: str | None = Field(description="worker running it")
    created_at: dt.datetime | None = Field(description="queued at (UTC)")
    updated_at: dt.datetime | None = Field(description="last progress report (UTC)")
    result: dict[str, Any] = Field(description="what a finished round produced (candidate version, metrics)")


class PolicyDecision(BaseModel):
    start: bool = Field(description="whether the worker's next policy tick starts a round")
    idle: bool = Field(
        description="that round is an idle round: no new data, fine-tune the promoted model on the whole buffer"
    )
    reason: str = Field(
        description="why the next round starts or waits, e.g. 'idle round 4: improving (+1.2 IoU over the last 3 "
        "rounds)', 'plateau: +0.2 IoU over the last 3 rounds (needs +0.5); waiting for new data', "
        "'12 new samples, waiting for 64', 'a round is running'",
        examples=["plateau: +0.2 IoU over the last 3 rounds (needs +0.5); waiting for new data"],
    )
    new_samples: int = Field(description="training samples not yet covered by a data round", ge=0)


class TrainingState(BaseModel):
    state: Literal["idle", "queued", "running"] = Field(description="what continual learning is doing now")
    current_model: str | None = Field(description="promoted world-model version")
    active: TrainingJob | None = Field(description="the running job, else the oldest queued one")
    history: list[TrainingJob] = Field(description="recent jobs of training rounds, newest first (at most 10)")
    queued: int = Field(description="round jobs waiting", ge=0)
    policy: PolicyDecision | None = Field(
        description="the continual-learning policy's view now (None when it is disabled in the settings)"
    )
    heartbeat_at: dt.datetime | None = Field(
        None, description="newest heartbeat of a worker on a running job, any kind (UTC); None when none runs"
    )
    heartbeat_age_s: float | None = Field(None, description="seconds since that heartbeat", ge=0)


class TrainingTriggered(BaseModel):
    job_id: int = Field(description="the round's first job (pseudo-gt), or the running round's newest job")
    status: str = Field(description="its status (queued, or running when one was already under way)")


# -- health -----------------------------------------------------------------------------------------------------


class Liveness(BaseModel):
    status: Literal["ok"] = Field(description="always ok while the process answers")


class Readiness(BaseModel):
    status: Literal["ready"] = Field(description="ready: the database answers and a model is loaded")
    model_version: str = Field(description="served model version")
