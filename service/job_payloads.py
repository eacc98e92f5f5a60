"""What a job carries: one payload model per job kind, and the progress model every handler reports.

The queue stores payloads and progress as JSON in the ``jobs`` table; these models are the one description of
that JSON. Producers build a model and store ``dump()``; readers ``model_validate`` the stored dict. Unknown keys
are kept (``extra="allow"``), so rows written before a field existed, or keys the queue adds itself
(``dedup_key``), still parse and survive a round trip. Progress is parsed leniently: a value of the wrong type
(an old row, a handler's slip) reads as absent instead of failing the whole status page.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field

from service.jobs import JobKind


class JobPayload(BaseModel):
    """The base of every payload: extra keys kept, ``dump`` gives the JSON the queue stores."""

    model_config = ConfigDict(extra="allow")

    def dump(self) -> dict[str, Any]:
        """The stored form: fields left at their defaults are omitted, as the hand-built dicts did."""
        return self.model_dump(mode="json", exclude_defaults=True)


class IngestPayload(JobPayload):
    log_id: int = Field(description="the drive log to ingest")
    path: str = Field(description="server-side path of the stored log file")
    object_key: str | None = Field(
        None,
        description="the log's key below the store's uploads/ prefix when uploads are kept in a bucket: a worker "
        "on another host fetches it from there into its own upload folder",
    )
    sha256: str | None = Field(None, description="sha256 of the log's bytes, hex")
    topic: str | None = Field(None, description="the lidar topic to read (default: the log's only point-cloud topic)")
    pose_topic: str | None = Field(None, description="the pose topic to read (default: the log's only pose topic)")


class RoundPayload(JobPayload):
    """The fields every job of a continual-learning round carries and hands on to the next job of the round."""

    round: int | None = Field(None, description="continual-learning round number")
    since_seq: int | None = Field(None, description="the round's new samples have an insertion seq above this")
    until_seq: int | None = Field(None, description="... and at most this")
    reason: str | None = Field(None, description="why the round started")
    idle: bool = Field(False, description="an idle round: no new data, fine-tune on the whole buffer")

    def round_fields(self) -> dict[str, Any]:
        """Only the round's own fields (no extras such as ``version``), for the next job of the round."""
        return self.model_dump(include=set(RoundPayload.model_fields))


class PseudoGtPayload(RoundPayload):
    """``pseudo-gt``: fine-tune stage 1, regenerate stale x_star (a data round's first job)."""


class FineTunePayload(RoundPayload):
    """``fine-tune``: fine-tune the HVAE on the round's replay mix (an idle round's first job)."""


class EvaluatePayload(RoundPayload):
    """``evaluate``: score and promote or reject a candidate."""

    version: str = Field(description="the candidate world-model version")


class RoadLabellerPayload(JobPayload):
    key: str = Field(description="what makes this job unique: 'train:<logs>' or 'relabel:<version>'")
    reason: str | None = Field(None, description="why it was queued")
    relabel_only: bool = Field(False, description="skip training; re-label with the promoted labeller only")


class WhereNextPayload(JobPayload):
    """``where-next``: map the promoted model's uncertainty over the buffer (queued after each promotion)."""

    version: str = Field(description="the world-model version to map (the one just promoted)")


PAYLOADS: dict[str, type[JobPayload]] = {
    JobKind.INGEST: IngestPayload,
    JobKind.PSEUDO_GT: PseudoGtPayload,
    JobKind.FINE_TUNE: FineTunePayload,
    JobKind.EVALUATE: EvaluatePayload,
    JobKind.ROAD_LABELLER: RoadLabellerPayload,
    JobKind.WHERE_NEXT: WhereNextPayload,
}


def parse_payload(kind: str, payload: dict[str, Any]) -> JobPayload:
    """The stored payload of a job of ``kind`` as its model."""
    return PAYLOADS[kind].model_validate(payload)


def _number(value: Any, cast: type[int] | type[float]) -> int | float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    number = cast(value)
    return number if number >= 0 else None


def _count(value: Any) -> int | None:
    number = _number(value, int)
    return int(number) if number is not None else None


def _amount(value: Any) -> float | None:
    number = _number(value, float)
    return float(number) if number is not None else None


def _text(value: Any) -> str | None:
    return value if isinstance(value, str) else None


def _losses(value: Any) -> dict[str, float]:
    if not isinstance(value, dict):
        return {}
    return {str(k): float(v) for k, v in value.items() if isinstance(v, int | float) and not isinstance(v, bool)}


Count = Annotated[int | None, BeforeValidator(_count)]
Amount = Annotated[float | None, BeforeValidator(_amount)]
Text = Annotated[str | None, BeforeValidator(_text)]
Losses = Annotated[dict[str, float], BeforeValidator(_losses)]


class JobProgress(BaseModel):
    """A job's last progress report (what the worker's heartbeat stores). Handlers set the fields that apply to
    them; a field absent from the report reads as None. Other keys a handler reports are kept as extras."""

    model_config = ConfigDict(extra="allow")

    stage: Text = Field(None, description="what the job is doing now, e.g. 'fine-tune' or 'evaluate'")
    round: Count = Field(None, description="continual-learning round")
    step: Count = Field(None, description="optimiser step reached (or items done in this stage)")
    steps: Count = Field(None, description="steps planned for this stage")
    losses: Losses = Field(default_factory=dict, description="latest losses by name (nats per cell)")
    steps_per_s: Amount = Field(None, description="optimiser steps per second")
    eta_s: Amount = Field(None, description="estimated seconds to the end of the stage")
    new_samples: Count = Field(None, description="the round's new samples")
    frames: Count = Field(None, description="ingestion: lidar frames read")
    frames_total: Count = Field(None, description="ingestion: frames in the log, when known")
    elapsed_s: Amount = Field(None, description="ingestion: seconds since it started")
    version: Text = Field(None, description="evaluation: the candidate version")
    which: Text = Field(None, description="evaluation: the model being scored")
    done: Count = Field(None, description="evaluation: validation states scored so far")
    states: Count = Field(None, description="evaluation: validation states in all")
    logs_done: Count = Field(None, description="re-labelling: logs done")
    logs_total: Count = Field(None, description="re-labelling: logs to do")
    states_done: Count = Field(None, description="where-next map: states sampled so far")
    states_total: Count = Field(None, description="where-next map: states to sample")

    def dump(self) -> dict[str, Any]:
        """The report as stored: only what the handler set (an explicit None clears an older value)."""
        return self.model_dump(mode="json", exclude_unset=True)
