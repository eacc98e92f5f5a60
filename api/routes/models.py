"""The model registry: versions with metrics, the promoted and the served one, promotion and rollback."""

from __future__ import annotations

import asyncio
import datetime as dt
from typing import Annotated

from fastapi import APIRouter, Path, Query

from api.deps import ApiKeyDep, ServicesDep
from api.problems import problem_responses
from api.schemas import CurrentModel, ModelList, ModelOut, ServedModel
from service.registry import MODEL_KINDS, WORLD_MODEL, ModelVersion

router = APIRouter(tags=["models"])

VersionPath = Annotated[str, Path(min_length=1, max_length=64, description="version name", examples=["wm-3"])]


def _out(version: ModelVersion) -> ModelOut:
    return ModelOut(
        kind=version.kind,
        version=version.version,
        parent=version.parent,
        preset=version.preset,
        status=version.status,
        metrics=version.metrics,
        created_at=version.created_at,
        promoted_at=version.promoted_at,
    )


@router.get("/v1/models", summary="Registered model versions, newest first", response_model=ModelList)
def list_models(
    services: ServicesDep,
    kind: Annotated[str | None, Query(description=f"only this kind: {' | '.join(MODEL_KINDS)}")] = None,
) -> ModelList:
    if kind is not None and kind not in MODEL_KINDS:
        return ModelList(items=[])
    return ModelList(items=[_out(v) for v in services.registry.list(kind)])


@router.get(
    "/v1/models/current",
    summary="The promoted world model and the one this server holds",
    response_model=CurrentModel,
)
def current_model(services: ServicesDep) -> CurrentModel:
    promoted = services.registry.current(WORLD_MODEL)
    status = services.sampling.status()
    served = ServedModel(
        version=status.version,
        preset=status.preset,
        grid_size=status.grid_size,
        loaded_at=dt.datetime.fromtimestamp(status.loaded_at, dt.UTC) if status.loaded_at else None,
        swaps=status.swaps,
        last_error=status.last_error,
    )
    return CurrentModel(promoted=_out(promoted) if promoted is not None else None, served=served)


@router.post(
    "/v1/models/{version}/promote",
    summary="Promote a world-model version (an older one: a rollback)",
    description="The servers load, smoke-test and swap to it within a poll period; a failed load keeps the old.",
    response_model=ModelOut,
    responses=problem_responses(401, 404, 409),
    dependencies=[ApiKeyDep],
)
async def promote_model(services: ServicesDep, version: VersionPath) -> ModelOut:
    promoted = await asyncio.to_thread(services.registry.promote, version, WORLD_MODEL)
    services.sampling.refresh_soon()
    return _out(promoted)
