"""Where to drive next: sample a world model on each log's stored states, place each state's per-cell uncertainty
(unobserved cells only; ``where_next.measure``: the entropy of the samples' mean road or the mutual information
between the samples) in the log's world tiles, and store the scored tiles (``replay.where_next``).

Each log's scores are multiplied by ``density ** where_next.density_weight``, its mean similarity to the map's
other logs (``perception.log_density``), so that a log unlike the rest ranks below an equally uncertain typical one:
uncertainty alone drove the most unfamiliar worlds first, and the model learnt least from them (docs/where-next.md).
The densities are stored in the map's info, so a ranking at a coarser tile size applies the same factors.

Bounded in time and memory: ``where_next.states_per_log`` states per log, evenly spaced along it, each sampled
``where_next.samples`` times; a log's states go through the model together, up to ``where_next.batch_samples``
samples per pass (one call per state spent most of the job on each call's fixed cost), only one pass's samples are
held at a time, and each tile keeps a few sums. A job past
``where_next.max_seconds`` stops after the log it is on and stores what it has, marked incomplete.
"""

from __future__ import annotations

import datetime as dt
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np
from pydantic import BaseModel, Field
from sqlalchemy.orm import Session, sessionmaker

from perception.grid import Channel
from perception.log_density import HISTOGRAM_BINS, densities, density_factor, road_intensity_histogram
from perception.uncertainty_tiles import LogUncertaintyMap, Tile, merge_tiles, top_places
from replay import where_next as store
from replay.records import SampleBatch
from replay.where_next import MapHeader, MapRecord
from service.errors import NotFoundError, ServiceError
from service.model_loading import ServableModel
from service.registry import ModelVersion
from service.request_batching import SampleRequest, forward_pass
from service.settings import Settings
from service.settings_where_next import Measure
from worldmodel.uncertainty import cell_uncertainty, mutual_information

log = logging.getLogger(__name__)


class _Buffer(Protocol):
    def get(self, ids: Sequence[int], *, skip_quarantined: bool = ...) -> SampleBatch: ...


class WhereNextValueError(ServiceError, ValueError):
    """A bad ``top`` or tile size for the where-next ranking."""


@dataclass(frozen=True)
class MapSummary:
    """What a map job did (its JSON result)."""

    version: str
    logs: int
    states: int
    tiles: int
    complete: bool
    seconds: float


def spaced(ids: Sequence[int], k: int) -> list[int]:
    """At most ``k`` of ``ids``, evenly spaced from the first to the last (all of them when there are fewer)."""
    if len(ids) <= k:
        return list(ids)
    picks = np.linspace(0, len(ids) - 1, k).round().astype(int)
    return [ids[i] for i in sorted(set(picks.tolist()))]


def compute_map(
    settings: Settings,
    factory: sessionmaker[Session],
    buffer: _Buffer,
    model: ServableModel,
    version: str,
    on_progress: Callable[[int, int], None] | None = None,
) -> MapSummary:
    """Map ``model``'s uncertainty over the buffer's logs and store it under ``version``."""
    wn = settings.where_next
    grid, extent = settings.perception.grid_size, settings.perception.extent_m
    started = time.monotonic()
    logs = store.logs_with_states(factory)[: wn.max_logs]
    plans = [(log_id, store.state_poses(factory, log_id)) for log_id in logs]
    total = sum(min(len(poses), wn.states_per_log) for _, poses in plans)
    per_log: list[tuple[int, list[Tile], np.ndarray]] = []  # each mapped log's tiles and density descriptor
    done = mapped = 0
    complete = True
    for log_id, poses in plans:
        if time.monotonic() - started > wn.max_seconds:
            complete = False
            log.warning("where-next map for %s: time budget spent after %d of %d logs", version, mapped, len(logs))
            break
        acc = LogUncertaintyMap(log_id, wn.tile_m, grid, extent)
        descriptor = np.zeros(HISTOGRAM_BINS, dtype=np.float64)
        for p in poses:
            acc.add_pose(p.id, p.pose)
        chosen = spaced([p.id for p in poses], wn.states_per_log)
        per_pass = max(1, wn.batch_samples // wn.samples)
        for start in range(0, len(chosen), per_pass):
            batch = buffer.get(chosen[start : start + per_pass], skip_quarantined=True)  # around corrupt blobs
            done += _add_states(acc, batch, model, wn.samples, wn.measure)
            for past in batch.x_past:  # what was observed: no model involved, so every state counts
                descriptor += road_intensity_histogram(np.asarray(past))
            if on_progress is not None:
                on_progress(done, total)
        per_log.append((log_id, acc.tiles(wn.visit_scale), descriptor))
        mapped += 1
    density = {log_id: float(d) for (log_id, _, _), d in zip(per_log, densities([d for *_, d in per_log]), strict=True)}
    tiles = [
        replace(t, score=t.score * density_factor(density[log_id], wn.density_weight))
        for log_id, mapped_tiles, _ in per_log
        for t in mapped_tiles
    ]
    seconds = round(time.monotonic() - started, 3)
    info = {
        "samples": wn.samples,
        "states_per_log": wn.states_per_log,
        "seconds": seconds,
        "logs_total": len(logs),
        "measure": wn.measure,
        "density_weight": wn.density_weight,
        "density": {str(log_id): round(d, 6) for log_id, d in density.items()},
    }
    store.write_map(factory, MapHeader(version, wn.tile_m, wn.visit_scale, mapped, done, complete, info), tiles)
    log.info("where-next map for %s: %d logs, %d states, %d tiles in %.1fs", version, mapped, done, len(tiles), seconds)
    return MapSummary(version, mapped, done, len(tiles), complete, seconds)


def _add_states(
    acc: LogUncertaintyMap, batch: SampleBatch, model: ServableModel, samples: int, measure: Measure = "entropy"
) -> int:
    """Sample ``batch``'s states in one model pass (each seeded by its state id, as one call per state would be)
    and add each state's per-cell ``measure`` to ``acc``; how many states. A state the model samples non-finite
    values for is left out with a warning: NaN would poison its tiles' sums (and the database refuses NaN scores)."""
    pasts = [np.asarray(x, np.float32) for x in batch.x_past]
    requests = [SampleRequest(past, samples, seed=state_id) for past, state_id in zip(pasts, batch.ids, strict=True)]
    for past, state_id, meta, worlds in zip(pasts, batch.ids, batch.metas, forward_pass(model, requests), strict=True):
        if not np.isfinite(worlds).all():
            log.warning("where-next: state %d left out: the model sampled non-finite values for it", state_id)
            continue
        acc.add_state(
            state_id, meta.pose_xy_yaw, cell_measure(worlds[:, Channel.ROAD], measure), past[Channel.OBSERVED] > 0.5
        )
    return len(requests)


def cell_measure(road_samples: np.ndarray, measure: Measure) -> np.ndarray:
    """Per-cell uncertainty (H, W) in bits of N road samples (N, H, W), as ``where_next.measure`` names it."""
    if measure == "mutual_information":
        return mutual_information(road_samples)
    return cell_uncertainty(road_samples).entropy


def log_factors(record: MapRecord) -> dict[int, float]:
    """Each log's score factor in a stored map, ``density ** density_weight`` (none in a map stored before the
    density term: every factor 1)."""
    weight = float(record.info.get("density_weight", 0.0))
    stored = record.info.get("density", {})
    return {int(log_id): density_factor(float(d), weight) for log_id, d in stored.items()}


@dataclass(frozen=True)
class Ranking:
    """The top places of the stored map at one tile size."""

    map: MapRecord
    tile_m: float
    places: list[Tile]


MAX_TOP = 1000


def check_ranking_values(top: int, tile_m: float | None) -> None:
    """``WhereNextValueError`` for a ``top`` outside 1..MAX_TOP or a tile size that is not positive and finite."""
    if isinstance(top, bool) or not 1 <= top <= MAX_TOP:
        raise WhereNextValueError(f"top must be an integer from 1 to {MAX_TOP}, got {top}")
    if tile_m is not None and not (np.isfinite(tile_m) and tile_m > 0):
        raise WhereNextValueError(f"tile size must be a positive number of metres, got {tile_m}")


def tile_factor(stored_m: float, tile_m: float) -> int:
    """How many stored tiles per side make one of ``tile_m``: it must be a whole multiple of the stored size."""
    factor = round(tile_m / stored_m)
    if factor < 1 or abs(factor * stored_m - tile_m) > 1e-6 * max(1.0, tile_m):
        raise WhereNextValueError(
            f"tile size {tile_m:g} m is not a whole multiple of the stored map's {stored_m:g} m tiles "
            f"(set where_next.tile_m and let the map job run again for finer tiles)"
        )
    return factor


def stored_map(factory: sessionmaker[Session]) -> MapRecord:
    """The stored map; ``NotFoundError`` before the first map job finished."""
    record = store.latest_map(factory)
    if record is None:
        raise NotFoundError("no where-next map yet: it is computed by a background job after a world model is promoted")
    return record


def ranking(factory: sessionmaker[Session], top: int, tile_m: float | None = None) -> Ranking:
    """The ``top`` places of the stored map, at its own tile size or a whole multiple of it."""
    check_ranking_values(top, tile_m)
    record = stored_map(factory)
    if tile_m is None or tile_factor(record.tile_m, tile_m) == 1:
        return Ranking(record, record.tile_m, store.top_tiles(factory, record.id, top))
    factor = tile_factor(record.tile_m, tile_m)
    merged = merge_tiles(store.map_tiles(factory, record.id), factor, record.visit_scale)
    # merge_tiles scores from the sums alone; the stored tiles' scores carry their log's density factor too.
    logs = log_factors(record)
    merged = [replace(t, score=t.score * logs.get(t.log_id, 1.0)) for t in merged]
    return Ranking(record, record.tile_m * factor, top_places(merged, top))


@dataclass(frozen=True)
class LogScore:
    """One log of the stored map as a whole: where-next's score of the log before any visit discount."""

    log_id: int
    name: str
    uncertainty: float  # mean of the map's measure (bits) over every unobserved cell its sampled states saw
    density: float | None  # mean similarity to the map's other logs (None in a map stored before the term)
    score: float  # uncertainty * density ** density_weight


def log_scores(factory: sessionmaker[Session]) -> list[LogScore]:
    """Every log of the stored map scored whole, best first (ties: by id): the order to drive logs again in."""
    record = stored_map(factory)
    factors, stored = log_factors(record), record.info.get("density", {})
    sums: dict[int, list[float]] = {}
    for t in store.map_tiles(factory, record.id):
        acc = sums.setdefault(t.log_id, [0.0, 0.0])
        acc[0] += t.entropy_sum
        acc[1] += t.cells
    out = []
    for log_id, name, _ in store.map_logs(factory, record.id):
        total, cells = sums.get(log_id, [0.0, 0.0])
        uncertainty = total / cells if cells else 0.0
        density = stored.get(str(log_id))
        score = uncertainty * factors.get(log_id, 1.0)
        out.append(LogScore(log_id, name, uncertainty, None if density is None else float(density), score))
    return sorted(out, key=lambda s: (-s.score, s.log_id))


class Place(BaseModel):
    """One tile of one log worth driving again, best first."""

    log_id: int = Field(description="the drive log whose odometry frame the tile is in")
    score: float = Field(
        description="mean_entropy / (1 + visits / visit_scale) * density ** density_weight (where_next.*)"
    )
    mean_entropy: float = Field(
        description="mean uncertainty (bits) over the tile's unobserved cells, by the map's measure: the entropy of "
        "the samples' mean road, or the mutual information between the samples"
    )
    density: float | None = Field(
        description="the log's mean similarity to the map's other logs, 0-1 (representativeness); None in a map "
        "stored before it was computed"
    )
    visits: int = Field(description="the log's stored states whose ego pose lies in the tile (already driven)")
    states_seen: int = Field(description="sampled states whose unobserved cells reached the tile")
    state_ids: list[int] = Field(description="ids of those states (GET /v1/replay/states/{id})")
    tile_centre: tuple[float, float] = Field(description="tile centre (x, y) in the log's odometry frame, metres")
    tile_m: float = Field(description="side of the tile in metres")
    pose: tuple[float, float, float] | None = Field(
        description="the log's stored ego pose (x, y, yaw in radians) nearest the tile centre: where to start"
    )
    pose_state_id: int | None = Field(description="the stored state at that pose")


class WhereNext(BaseModel):
    """The top places of the stored map and which model it describes."""

    model_version: str = Field(description="the world-model version the map was computed for")
    current_version: str | None = Field(description="the promoted world-model version now")
    stale: bool = Field(description="the map describes another version than the promoted one (a new map is due)")
    computed_at: dt.datetime = Field(description="when the map job stored the map (UTC)")
    complete: bool = Field(description="false when the job's time budget left logs out")
    logs: int = Field(description="logs in the map")
    states: int = Field(description="states sampled for the map")
    tile_m: float = Field(description="side of the tiles ranked here, metres")
    measure: str = Field(description="the per-cell uncertainty the map sums: entropy or mutual_information")
    density_weight: float = Field(description="the power of each log's density its scores were multiplied by")
    places: list[Place] = Field(description="the top places, best first")


def answer(factory: sessionmaker[Session], current: ModelVersion | None, top: int, tile_m: float | None) -> WhereNext:
    """The ranking as the API and ``pwm where-next`` give it, against ``current`` (the promoted model)."""
    ranked = ranking(factory, top, tile_m)
    record = ranked.map
    return WhereNext(
        model_version=record.model_version,
        current_version=current.version if current else None,
        stale=current is None or current.version != record.model_version,
        computed_at=record.computed_at,
        complete=record.complete,
        logs=record.logs,
        states=record.states,
        tile_m=ranked.tile_m,
        measure=str(record.info.get("measure", "entropy")),
        density_weight=float(record.info.get("density_weight", 0.0)),
        places=[_place(t, record.info.get("density", {})) for t in ranked.places],
    )


def _place(t: Tile, density: dict[str, float]) -> Place:
    stored = density.get(str(t.log_id))
    return Place(
        log_id=t.log_id,
        score=round(t.score, 6),
        mean_entropy=round(t.mean_entropy, 6),
        density=None if stored is None else float(stored),
        visits=t.visits,
        states_seen=t.states_seen,
        state_ids=list(t.state_ids),
        tile_centre=t.centre,
        tile_m=t.tile_m,
        pose=t.nearest_pose,
        pose_state_id=t.nearest_state_id,
    )


def log_tiles(factory: sessionmaker[Session], log_id: int) -> tuple[MapRecord, list[Tile]]:
    """One log's tiles in the stored map; ``NotFoundError`` when the map has none for it."""
    record = stored_map(factory)
    tiles = store.map_tiles(factory, record.id, log_id)
    if not tiles:
        raise NotFoundError(f"log {log_id} is not in the where-next map of {record.model_version}")
    return record, tiles


def map_logs(factory: sessionmaker[Session]) -> tuple[MapRecord, list[tuple[int, str, int]]]:
    """The stored map and (log id, name, tiles) of each of its logs."""
    record = stored_map(factory)
    return record, store.map_logs(factory, record.id)
