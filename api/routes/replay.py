"""Replay-buffer statistics."""

from __future__ import annotations

from fastapi import APIRouter

from api.deps import ServicesDep
from api.problems import problem_responses
from replay.records import BufferStats

router = APIRouter(tags=["replay"])


@router.get(
    "/v1/replay/stats",
    summary="Replay buffer statistics: samples, logs, bytes, splits, coverage, sampler counters",
    response_model=BufferStats,
    responses=problem_responses(503),
)
def replay_stats(services: ServicesDep) -> BufferStats:
    stats: BufferStats = services.replay().stats()
    return stats
