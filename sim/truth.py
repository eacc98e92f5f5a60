"""Read the true world back from a simulated log: the ``world_truth.npz`` attachment and its ``pwm.world``
transform, for scoring predictions against the complete road map.
"""

from __future__ import annotations

import io
import os
import zipfile
from dataclasses import dataclass

import numpy as np
from mcap.reader import make_reader
from numpy.typing import NDArray

from perception.grid import Channel, GridSpec, empty_state
from sim.errors import SimError

TRUTH_ATTACHMENT = "world_truth.npz"
WORLD_METADATA = "pwm.world"


@dataclass
class WorldTruth:
    """The true rasters of a simulated world. ``col = floor((x - ox) / cell)``, ``row = floor((y - oy) / cell)``."""

    road: NDArray[np.bool_]
    intensity: NDArray[np.float32]
    labels: NDArray[np.uint8] | None
    origin_xy: tuple[float, float]
    cell_m: float
    style: str
    seed: int

    def cells(
        self, x: NDArray[np.floating], y: NDArray[np.floating]
    ) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.bool_]]:
        """(rows, cols, inside) of world points."""
        rows = np.floor((y - self.origin_xy[1]) / self.cell_m).astype(np.intp)
        cols = np.floor((x - self.origin_xy[0]) / self.cell_m).astype(np.intp)
        inside = (rows >= 0) & (rows < self.road.shape[0]) & (cols >= 0) & (cols < self.road.shape[1])
        return rows, cols, inside

    def road_at(self, x: NDArray[np.floating], y: NDArray[np.floating]) -> NDArray[np.bool_]:
        """Whether world points lie on the road (False beyond the raster)."""
        rows, cols, inside = self.cells(x, y)
        out = np.zeros(np.shape(x), dtype=bool)
        out[inside] = self.road[rows[inside], cols[inside]]
        return out

    def true_road(self, pose_xy_yaw: tuple[float, float, float], grid: GridSpec) -> NDArray[np.float32]:
        """ROAD, INTENSITY and OBSERVED of the true state around a pose (perception convention); see
        ``sim.world.World.true_state`` for the full six channels when the world itself is at hand."""
        px, py, yaw = (float(v) for v in pose_xy_yaw)
        centres = grid.cell_centres()
        c, s = np.cos(yaw), np.sin(yaw)
        wx = px + c * centres[..., 0] - s * centres[..., 1]
        wy = py + s * centres[..., 0] + c * centres[..., 1]
        rows, cols, inside = self.cells(wx, wy)
        rows_c = np.clip(rows, 0, self.road.shape[0] - 1)
        cols_c = np.clip(cols, 0, self.road.shape[1] - 1)
        state = empty_state(grid)
        road = self.road[rows_c, cols_c] & inside
        state[Channel.ROAD] = road
        state[Channel.INTENSITY] = np.where(road, self.intensity[rows_c, cols_c], 0.0)
        state[Channel.OBSERVED] = 1.0
        return state


def read_truth(path: str | os.PathLike[str]) -> WorldTruth | None:
    """The world truth of a simulated log, or None when the log carries none (a real drive)."""
    try:
        with open(path, "rb") as stream:
            reader = make_reader(stream)
            meta = next((m.metadata for m in reader.iter_metadata() if m.name == WORLD_METADATA), None)
            blob = next((a.data for a in reader.iter_attachments() if a.name == TRUTH_ATTACHMENT), None)
    except OSError as exc:
        raise SimError(f"cannot read {path}: {exc.strerror or exc}") from exc
    except Exception as exc:  # the mcap reader raises bare struct/zstd errors on damaged files
        raise SimError(f"cannot read the world truth of {path}: {exc}") from exc
    if blob is None or meta is None:
        return None
    try:
        with np.load(io.BytesIO(blob), allow_pickle=False) as npz:
            road = npz["road"].astype(bool)
            intensity = npz["intensity_u8"].astype(np.float32) / 255.0
            labels = npz["labels"] if "labels" in npz.files else None
        origin = (float(meta["origin_x"]), float(meta["origin_y"]))
        cell = float(meta["cell_m"])
    except (KeyError, ValueError, zipfile.BadZipFile, OSError) as exc:
        raise SimError(f"the world truth in {path} is malformed: {exc}") from exc
    return WorldTruth(road, intensity, labels, origin, cell, meta.get("style", ""), int(meta.get("seed", "0")))
