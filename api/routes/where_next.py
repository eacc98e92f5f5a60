"""Where to drive next: the top places of the stored where-next map, and each log's map as a picture (the
dashboard's Where next page). Answers come from the stored map (``service.where_next``), never from sampling."""

from __future__ import annotations

import datetime as dt
from typing import Annotated

from fastapi import APIRouter, Path, Query
from fastapi.responses import Response
from pydantic import BaseModel, Field

from api.deps import ServicesDep
from api.problems import problem_responses
from perception.render import png_bytes
from perception.uncertainty_tiles import map_rgb
from service import where_next
from service.registry import WORLD_MODEL
from service.where_next import WhereNext

router = APIRouter(tags=["where-next"])


class MapLog(BaseModel):
    log_id: int = Field(description="drive log id")
    name: str = Field(description="the log's original file name")
    tiles: int = Field(description="tiles of the log in the map")
    image: str = Field(description="path of the log's map picture (PNG)")


class MapLogs(BaseModel):
    """The logs of the stored map, for a page that shows each one's picture."""

    model_version: str = Field(description="the world-model version the map was computed for")
    computed_at: dt.datetime = Field(description="when the map job stored the map (UTC)")
    max_score: float = Field(description="the best score of the map: the top of every picture's colour scale")
    items: list[MapLog] = Field(description="one entry per log, by id")


Top = Annotated[int, Query(ge=1, le=where_next.MAX_TOP, description="how many places")]
TileM = Annotated[
    float | None,
    Query(
        gt=0,
        le=10_000,
        description="tile side in metres: the stored map's (default) or a whole multiple of it (coarser tiles)",
    ),
]


@router.get(
    "/v1/where-next",
    summary="The top places to drive next: where the promoted model's samples disagree most",
    response_model=WhereNext,
    responses=problem_responses(400, 404),
)
def get_where_next(services: ServicesDep, top: Top = 10, tile_m: TileM = None) -> WhereNext:
    return where_next.answer(services.factory, services.registry.current(WORLD_MODEL), top, tile_m)


@router.get(
    "/v1/where-next/logs",
    summary="The logs of the stored where-next map, each with its picture",
    response_model=MapLogs,
    responses=problem_responses(404),
)
def map_logs(services: ServicesDep) -> MapLogs:
    record, logs = where_next.map_logs(services.factory)
    best = where_next.ranking(services.factory, 1).places
    return MapLogs(
        model_version=record.model_version,
        computed_at=record.computed_at,
        max_score=best[0].score if best else 0.0,
        items=[MapLog(log_id=i, name=name, tiles=n, image=f"/v1/where-next/logs/{i}/map.png") for i, name, n in logs],
    )


@router.get(
    "/v1/where-next/logs/{log_id}/map.png",
    summary="One log's where-next map as a PNG: tile scores, north up, black to yellow",
    response_class=Response,
    responses={
        200: {"content": {"image/png": {"schema": {"type": "string", "format": "binary"}}}},
        **problem_responses(404),
    },
)
def map_png(
    services: ServicesDep, log_id: Annotated[int, Path(ge=1, le=2**31 - 1, description="drive log id")]
) -> Response:
    _, tiles = where_next.log_tiles(services.factory, log_id)
    best = where_next.ranking(services.factory, 1).places
    png = png_bytes(map_rgb(tiles, best[0].score if best else 1.0))
    return Response(png, media_type="image/png", headers={"Cache-Control": "no-cache"})
