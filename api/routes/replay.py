"""Replay-buffer statistics, its growth over time, and its stored states (the dashboard's Explore page samples
from them)."""

from __future__ import annotations

import asyncio
import dataclasses
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Path, Query
from fastapi.responses import Response

from api.deps import ServicesDep
from api.npy import NPY_MEDIA_TYPE, encode_npy
from api.problems import ApiProblem, problem_responses
from api.schemas import StoredStateList, StoredStateOut, Timeline, TimelinePointOut
from replay import queries
from replay.records import BufferStats

# Every replay route reads the buffer, so every one answers 503 when the buffer could not be opened.
router = APIRouter(tags=["replay"], responses=problem_responses(503))


@router.get(
    "/v1/replay/stats",
    summary="Replay buffer statistics: samples, logs, bytes, splits, coverage, sampler counters",
    response_model=BufferStats,
)
def replay_stats(
    services: ServicesDep,
    per_log: Annotated[
        bool, Query(description="include the per-log breakdown (false: an empty list, a small answer at many logs)")
    ] = True,
) -> BufferStats:
    stats: BufferStats = services.replay().stats(per_log=per_log)
    return stats


@router.get(
    "/v1/replay/timeline",
    summary="The buffer's growth: cumulative logs and samples by log registration time",
    response_model=Timeline,
)
def replay_timeline(
    services: ServicesDep,
    points: Annotated[int, Query(ge=1, le=1000, description="at most this many points")] = 100,
) -> Timeline:
    services.replay()  # 503 with the reason when there is no buffer
    timeline = queries.samples_timeline(services.factory, points)
    return Timeline(points=[TimelinePointOut(**dataclasses.asdict(p)) for p in timeline])


@router.get(
    "/v1/replay/states",
    summary="Stored states of one split (validation by default), one page of them",
    response_model=StoredStateList,
)
def list_states(
    services: ServicesDep,
    split: Annotated[Literal["train", "val"], Query(description="train | val")] = "val",
    limit: Annotated[int, Query(ge=1, le=1000, description="states per page")] = 100,
    offset: Annotated[int, Query(ge=0, le=2**31 - 1, description="states to skip")] = 0,
) -> StoredStateList:
    services.replay()
    items = queries.stored_states(services.factory, split, limit, offset)
    return StoredStateList(
        items=[StoredStateOut(**dataclasses.asdict(s)) for s in items],
        total=queries.count_samples(services.factory, split),
    )


@router.get(
    "/v1/replay/states/{sample_id}",
    summary="One stored state's arrays as .npy",
    description=(
        "`view=x_past` (default): the (6, H, W) float32 partial state the model is conditioned on, ready to post "
        "as an `application/x-npy` body to `POST /v1/sample`; `view=x_full`: the complete view of the same place; "
        "`view=x_star`: its pseudo ground truth (404 when it has none). Channels in the perception layout; values "
        "in probability space [0, 1]."
    ),
    response_class=Response,
    responses={
        200: {"content": {NPY_MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"}}}},
        **problem_responses(404),
    },
)
async def state_arrays(
    services: ServicesDep,
    sample_id: Annotated[int, Path(ge=1, le=2**31 - 1, description="sample id")],
    view: Annotated[Literal["x_past", "x_full", "x_star"], Query(description="which array")] = "x_past",
) -> Response:
    buffer = services.replay()
    state = await asyncio.to_thread(queries.stored_state, services.factory, sample_id)
    if state is None:
        raise ApiProblem(404, "not-found", "Not found", f"sample {sample_id} is not in the buffer")
    if view == "x_star" and not state.has_x_star:
        raise ApiProblem(404, "not-found", "Not found", f"sample {sample_id} has no pseudo ground truth")
    batch = await asyncio.to_thread(buffer.get, [sample_id])
    array = {"x_past": batch.x_past, "x_full": batch.x_full, "x_star": batch.x_target}[view][0]
    payload = await asyncio.to_thread(encode_npy, np.ascontiguousarray(array, dtype=np.float32))
    return Response(payload, media_type=NPY_MEDIA_TYPE, headers={"X-Sample-Id": str(sample_id)})
