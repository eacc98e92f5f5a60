"""What the buffer accepts: checks on incoming samples and pseudo ground truth, before anything is written."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from perception.grid import N_CHANNELS, SUPPORTED_SIZES
from perception.sample import BevSample
from replay.errors import InvalidSampleError

MAX_TRAJECTORY_POINTS = 100_000


def check_state(name: str, state: object, grid_size: int | None = None) -> NDArray[np.float32]:
    """A (6, H, W) floating array in [0, 1] as float32; ``InvalidSampleError`` otherwise."""
    if not isinstance(state, np.ndarray):
        raise InvalidSampleError(f"{name} must be a numpy array, got {type(state).__name__}")
    if not np.issubdtype(state.dtype, np.floating):
        raise InvalidSampleError(f"{name} must be floating point, got {state.dtype}")
    if state.ndim != 3 or state.shape[0] != N_CHANNELS or state.shape[1] != state.shape[2]:
        raise InvalidSampleError(f"{name} must have shape ({N_CHANNELS}, H, H), got {state.shape}")
    size = state.shape[1]
    if size not in SUPPORTED_SIZES:
        raise InvalidSampleError(f"{name} grid size {size} is not one of {SUPPORTED_SIZES}")
    if grid_size is not None and size != grid_size:
        raise InvalidSampleError(f"{name} has grid size {size}, this buffer holds {grid_size}")
    low, high = float(state.min()), float(state.max())
    # NaN makes min/max NaN, which fails both comparisons; infinities fail the range.
    if not (low >= 0.0 and high <= 1.0):
        if math.isnan(low) or math.isnan(high):
            raise InvalidSampleError(f"{name} contains NaN")
        raise InvalidSampleError(f"{name} values must lie in [0, 1], got [{low:g}, {high:g}]")
    return np.ascontiguousarray(state, dtype=np.float32)


def check_sample(index: int, sample: object, grid_size: int | None) -> int:
    """Validate one sample; returns its grid size."""
    if not isinstance(sample, BevSample):
        raise InvalidSampleError(f"sample {index} must be a BevSample, got {type(sample).__name__}")
    where = f"sample {index}"
    past = check_state(f"{where} x_past", sample.x_past, grid_size)
    check_state(f"{where} x_full", sample.x_full, past.shape[1])
    if sample.x_star is not None:
        check_state(f"{where} x_star", sample.x_star, past.shape[1])
    trajectory = sample.trajectory
    if not isinstance(trajectory, np.ndarray) or trajectory.ndim != 2 or trajectory.shape[1] != 3:
        raise InvalidSampleError(f"{where} trajectory must be a (T, 3) array")
    if len(trajectory) > MAX_TRAJECTORY_POINTS or not np.issubdtype(trajectory.dtype, np.floating):
        raise InvalidSampleError(f"{where} trajectory must be floating point with at most {MAX_TRAJECTORY_POINTS} rows")
    if not np.isfinite(trajectory).all():
        raise InvalidSampleError(f"{where} trajectory has non-finite values")
    meta = sample.meta
    pose = tuple(meta.pose_xy_yaw)
    if len(pose) != 3 or not all(math.isfinite(float(v)) for v in pose):
        raise InvalidSampleError(f"{where} pose must be three finite numbers")
    if int(meta.frame_index) < 0 or not -(2**63) <= int(meta.timestamp_ns) < 2**63:
        raise InvalidSampleError(f"{where} has an invalid frame index or timestamp")
    if not all(isinstance(v, int | float) and math.isfinite(v) for v in sample.extras.values()):
        raise InvalidSampleError(f"{where} extras must be finite numbers")
    return int(past.shape[1])


def check_batch(samples: Sequence[object], grid_size: int | None) -> int | None:
    """Validate a batch (all or nothing); returns the common grid size (None for an empty batch)."""
    size = grid_size
    for index, sample in enumerate(samples):
        size = check_sample(index, sample, size)
    return size


def check_losses(losses: Sequence[float] | NDArray[np.floating], count: int) -> NDArray[np.float64]:
    values = np.asarray(losses, dtype=np.float64).reshape(-1)
    if len(values) != count:
        raise InvalidSampleError(f"got {len(values)} losses for {count} ids")
    if not np.isfinite(values).all():
        raise InvalidSampleError("losses must be finite")
    return values
