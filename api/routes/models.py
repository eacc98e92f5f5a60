"""The model registry: versions with metrics, the promoted and the served one, promotion and rollback."""

from __future__ import annotations

import asyncio
import dataclasses
import datetime as dt
from pathlib import Path
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query
from fastapi import Path as PathParam

from api.deps import ApiKeyDep, ServicesDep
from api.problems import problem_responses
from api.schemas import CurrentModel, LossCurve, ModelList, ModelOut, ServedModel
from service.base_models import is_base
from service.registry import MODEL_KINDS, WORLD_MODEL, ModelVersion
from worldmodel.checkpoint import read_checkpoint

router = APIRouter(tags=["models"])

VersionPath = Annotated[str, PathParam(min_length=1, max_length=64, description="version name", examples=["wm-3"])]


def _out(version: ModelVersion) -> ModelOut:
    # The version's own fields by name (ModelOut leaves out its id and path), and whether it is a shipped base model.
    return ModelOut.model_validate({**dataclasses.asdict(version), "base": is_base(version.metrics)})


@router.get("/v1/models", summary="Registered model versions, newest first", response_model=ModelList)
def list_models(
    services: ServicesDep,
    kind: Annotated[str | None, Query(description=f"only this kind: {' | '.join(MODEL_KINDS)}")] = None,
) -> ModelList:
    if kind is not None and kind not in MODEL_KINDS:
        return ModelList(items=[])
    items = [_out(v) for v in services.registry.list(kind)]
    status = services.sampling.status()
    if status.backend_warning is not None:
        for item in items:
            if item.kind == WORLD_MODEL and item.version == status.version:
                item.backend_warning = status.backend_warning
    return ModelList(items=items)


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
        backend=status.backend,
        backend_warning=status.backend_warning,
    )
    return CurrentModel(promoted=_out(promoted) if promoted is not None else None, served=served)


def _loss_curve(version: ModelVersion, points: int) -> LossCurve:
    """The per-step losses the version's checkpoint keeps (``state.json``), bucket means of at most ``points``."""
    loaded = read_checkpoint(Path(version.path))
    losses = np.asarray([float(x) for x in loaded.state.get("losses", [])], dtype=np.float64)
    last_step = int(loaded.state["step"])
    first_step = last_step - len(losses) + 1
    stride = max(1, -(-len(losses) // points))
    steps: list[int] = []
    means: list[float] = []
    for start in range(0, len(losses), stride):
        bucket = losses[start : start + stride]
        finite = bucket[np.isfinite(bucket)]
        if len(finite):
            steps.append(first_step + start + len(bucket) - 1)
            means.append(float(finite.mean()))
    return LossCurve(version=version.version, steps=steps, losses=means, total_steps=len(losses))


@router.get(
    "/v1/models/{version}/losses",
    summary="A world-model version's learning curve: training loss per optimiser step",
    response_model=LossCurve,
    responses=problem_responses(404, 503),
)
async def model_losses(
    services: ServicesDep,
    version: VersionPath,
    points: Annotated[int, Query(ge=1, le=5000, description="at most this many points (bucket means)")] = 500,
) -> LossCurve:
    found = await asyncio.to_thread(services.registry.get, version, WORLD_MODEL)
    return await asyncio.to_thread(_loss_curve, found, points)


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
