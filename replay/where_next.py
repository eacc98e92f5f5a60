"""The stored where-next map: write one map (replacing the older ones) and read its best tiles, and the reads the
map job needs (each log's stored states and their poses). The service never names these tables; it asks here.

Only the newest map is kept: a map is recomputed whole after each promotion, and the API compares its
``model_version`` with the promoted one, so a stale map is visible rather than silently served as fresh.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session, sessionmaker

from perception.uncertainty_tiles import Tile
from replay.db import transaction
from replay.schema import LogRow, SampleRow, WhereNextMapRow, WhereNextTileRow


@dataclass(frozen=True)
class MapHeader:
    """What a map job stores about its map beside the tiles (the columns of the same names)."""

    model_version: str
    tile_m: float
    visit_scale: float
    logs: int
    states: int
    complete: bool
    info: dict[str, Any]


@dataclass(frozen=True)
class MapRecord(MapHeader):
    """A stored map's header, with its id and when it was stored."""

    id: int
    computed_at: dt.datetime


@dataclass(frozen=True)
class StatePose:
    """A stored state's id and ego pose (x, y, yaw) in its log's odometry frame."""

    id: int
    pose: tuple[float, float, float]


def write_map(factory: sessionmaker[Session], header: MapHeader, tiles: Sequence[Tile]) -> MapRecord:
    """Store a map and its tiles in one transaction, dropping every older map (readers see the old or the new)."""
    with transaction(factory) as session:
        session.execute(delete(WhereNextTileRow))
        session.execute(delete(WhereNextMapRow))
        row = WhereNextMapRow(**asdict(header))  # a copy: the stored info is not the caller's dict
        session.add(row)
        session.flush()
        session.add_all([_tile_row(row.id, t) for t in tiles])
        session.flush()
        return _map(row)


def latest_map(factory: sessionmaker[Session]) -> MapRecord | None:
    """The stored map, or None before the first map job finished."""
    with factory() as session:
        row = session.scalars(select(WhereNextMapRow).order_by(WhereNextMapRow.id.desc()).limit(1)).first()
        return _map(row) if row is not None else None


def top_tiles(factory: sessionmaker[Session], map_id: int, k: int) -> list[Tile]:
    """The ``k`` best-scored tiles of a map (one scan of its score index)."""
    query = (
        select(WhereNextTileRow, WhereNextMapRow.tile_m)
        .join(WhereNextMapRow, WhereNextMapRow.id == WhereNextTileRow.map_id)
        .where(WhereNextTileRow.map_id == map_id)
        .order_by(WhereNextTileRow.score.desc(), WhereNextTileRow.log_id, WhereNextTileRow.ix, WhereNextTileRow.iy)
        .limit(k)
    )
    with factory() as session:
        return [_tile(row, tile_m) for row, tile_m in session.execute(query)]


def map_tiles(factory: sessionmaker[Session], map_id: int, log_id: int | None = None) -> list[Tile]:
    """Every tile of a map (of one log with ``log_id``)."""
    query = (
        select(WhereNextTileRow, WhereNextMapRow.tile_m)
        .join(WhereNextMapRow, WhereNextMapRow.id == WhereNextTileRow.map_id)
        .where(WhereNextTileRow.map_id == map_id)
    )
    if log_id is not None:
        query = query.where(WhereNextTileRow.log_id == log_id)
    with factory() as session:
        return [_tile(row, tile_m) for row, tile_m in session.execute(query)]


def map_logs(factory: sessionmaker[Session], map_id: int) -> list[tuple[int, str, int]]:
    """(log id, name, tiles) of every log in a map, by id."""
    query = (
        select(WhereNextTileRow.log_id, LogRow.original_name, func.count())
        .join(LogRow, LogRow.id == WhereNextTileRow.log_id)
        .where(WhereNextTileRow.map_id == map_id)
        .group_by(WhereNextTileRow.log_id, LogRow.original_name)
        .order_by(WhereNextTileRow.log_id)
    )
    with factory() as session:
        return [(int(a), str(b), int(c)) for a, b, c in session.execute(query)]


def logs_with_states(factory: sessionmaker[Session]) -> list[int]:
    """Ids of the logs that hold stored states, oldest first."""
    query = select(SampleRow.log_id).group_by(SampleRow.log_id).order_by(SampleRow.log_id)
    with factory() as session:
        return [int(i) for i in session.scalars(query)]


def state_poses(factory: sessionmaker[Session], log_id: int) -> list[StatePose]:
    """Every stored state of a log with its pose, in the order it was driven (frame index)."""
    query = (
        select(SampleRow.id, SampleRow.pose_x, SampleRow.pose_y, SampleRow.pose_yaw)
        .where(SampleRow.log_id == log_id)
        .order_by(SampleRow.frame_index, SampleRow.id)
    )
    with factory() as session:
        return [StatePose(int(i), (float(x), float(y), float(yaw))) for i, x, y, yaw in session.execute(query)]


# The fields of a Tile stored as a column of the same name, both ways; the state ids, the pose and the tile size
# (the map's) are stored in a shape of their own.
_TILE_COLUMNS = ("log_id", "ix", "iy", "score", "entropy_sum", "cells", "visits", "nearest_state_id")


def _tile_row(map_id: int, t: Tile) -> WhereNextTileRow:
    pose = t.nearest_pose
    return WhereNextTileRow(
        map_id=map_id,
        state_ids={"ids": list(t.state_ids)},
        pose_x=pose[0] if pose else None,
        pose_y=pose[1] if pose else None,
        pose_yaw=pose[2] if pose else None,
        **{name: getattr(t, name) for name in _TILE_COLUMNS},
    )


def _tile(row: WhereNextTileRow, tile_m: float) -> Tile:
    pose = (row.pose_x, row.pose_y, row.pose_yaw)
    ids = row.state_ids.get("ids", []) if isinstance(row.state_ids, dict) else []
    return Tile(
        tile_m=float(tile_m),
        state_ids=tuple(int(i) for i in ids),
        nearest_pose=None if any(v is None for v in pose) else (float(pose[0]), float(pose[1]), float(pose[2])),  # type: ignore[arg-type]
        **{name: getattr(row, name) for name in _TILE_COLUMNS},
    )


def _map(row: WhereNextMapRow) -> MapRecord:
    at = row.computed_at
    header: dict[str, Any] = {f.name: getattr(row, f.name) for f in fields(MapHeader)} | {"info": dict(row.info or {})}
    # SQLite hands back naive UTC.
    return MapRecord(**header, id=row.id, computed_at=at.replace(tzinfo=dt.UTC) if at.tzinfo is None else at)
