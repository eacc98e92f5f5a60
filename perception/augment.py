"""Augmentation of world states: one random geometric transform applied identically to every channel of every
state in a stack (past, full, x_star stay aligned), plus the paper's intensity sharpen / blur / scale.

Geometry (rotation, translation, zoom, smooth polynomial warp) is one inverse map sampled with nearest
neighbour, so the road channel keeps its exact values (0.5 stays "unseen") and the observed mask stays binary;
cells mapped from outside the grid become unseen. Then a random multiple of 90 degrees (exact, no resampling).
Translation and warp are physical ranges in metres, converted with the grid's cell size, so one setting means the
same shift of the world at 64, 128 or 256 cells.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from perception.grid import UNSEEN_ROAD, Channel


@dataclass(frozen=True)
class AugmentParams:
    """Ranges of the random transform (0 switches a part off). Distances in metres, angles in degrees."""

    max_rotation_deg: float = 180.0
    max_translation_m: float = 10.0  # the paper's "about 10 m" (32 cells at its 256 cells over 80 m)
    max_zoom: float = 0.1  # scale in [1 - z, 1 + z]
    warp_strength_m: float = 0.625  # peak displacement of the smooth quadratic warp (the paper code's 2 cells)
    rot90: bool = True
    intensity: bool = True  # sharpen or blur, then scale, the intensity channel
    max_intensity_scale: float = 0.2

    def __post_init__(self) -> None:
        if min(self.max_rotation_deg, self.max_translation_m, self.max_zoom, self.warp_strength_m) < 0:
            raise ValueError("augmentation ranges must not be negative")
        if self.max_zoom >= 1:
            raise ValueError(f"max_zoom must be below 1, got {self.max_zoom}")


def augment(
    states: NDArray[np.float32],
    rng: np.random.Generator,
    params: AugmentParams = AugmentParams(),
    *,
    cell_m: float,
) -> NDArray[np.float32]:
    """Augment a stack of states ``(N, C, H, W)`` (or one ``(C, H, W)``) with one random transform for all.

    ``cell_m`` is the side of one grid cell in metres (``GridSpec.cell_m``): it turns the metre ranges of
    ``params`` into cells.
    """
    single = states.ndim == 3
    stack = states[None] if single else states
    if stack.ndim != 4 or stack.shape[-1] != stack.shape[-2]:
        raise ValueError(f"expected (N, C, H, W) square states, got shape {states.shape}")
    if not cell_m > 0:
        raise ValueError(f"cell_m must be positive, got {cell_m}")
    out = _warp(stack, rng, params, cell_m)
    if params.rot90:
        out = np.rot90(out, k=int(rng.integers(4)), axes=(-2, -1))
    if params.intensity and stack.shape[1] > Channel.INTENSITY:
        out = _intensity(out, rng, params)
    out = np.ascontiguousarray(out, dtype=np.float32)
    return out[0] if single else out


def max_shift_cells(params: AugmentParams, cell_m: float) -> tuple[float, float]:
    """The translation and warp ranges of ``params`` in cells of side ``cell_m``."""
    return params.max_translation_m / cell_m, params.warp_strength_m / cell_m


def _warp(
    stack: NDArray[np.float32], rng: np.random.Generator, params: AugmentParams, cell_m: float
) -> NDArray[np.float32]:
    size = stack.shape[-1]
    max_translation, warp_strength = max_shift_cells(params, cell_m)
    angle = np.deg2rad(rng.uniform(-params.max_rotation_deg, params.max_rotation_deg))
    zoom = 1.0 + rng.uniform(-params.max_zoom, params.max_zoom)
    shift = rng.uniform(-max_translation, max_translation, 2)
    # Output cell -> source cell, about the centre: rotate, scale, shift, then a smooth quadratic bend.
    centre = (size - 1) / 2
    r, c = np.meshgrid(np.arange(size) - centre, np.arange(size) - centre, indexing="ij")
    cos, sin = np.cos(angle), np.sin(angle)
    src_r = (cos * r - sin * c) / zoom + shift[0]
    src_c = (sin * r + cos * c) / zoom + shift[1]
    if warp_strength > 0:
        coeff = rng.uniform(-1, 1, (2, 3)) * warp_strength
        u, v = r / centre, c / centre
        src_r = src_r + coeff[0, 0] * u * u + coeff[0, 1] * u * v + coeff[0, 2] * v * v
        src_c = src_c + coeff[1, 0] * u * u + coeff[1, 1] * u * v + coeff[1, 2] * v * v
    rows = np.rint(src_r + centre).astype(np.int64)
    cols = np.rint(src_c + centre).astype(np.int64)
    inside = (rows >= 0) & (rows < size) & (cols >= 0) & (cols < size)
    out = np.zeros_like(stack)
    out[:, :, inside] = stack[:, :, rows[inside], cols[inside]]
    out[:, Channel.ROAD, ~inside] = UNSEEN_ROAD  # from outside the grid: never observed
    return out


def _intensity(stack: NDArray[np.float32], rng: np.random.Generator, params: AugmentParams) -> NDArray[np.float32]:
    """Sharpen or blur, then scale, the intensity of road cells (the same for every state of the stack)."""
    from scipy import ndimage  # here, not at import: the settings import this module for its defaults

    out = np.array(stack, copy=True)
    kind = rng.integers(3)  # 0 none, 1 blur, 2 sharpen
    sigma = rng.uniform(0.5, 1.5)
    scale = 1.0 + rng.uniform(-params.max_intensity_scale, params.max_intensity_scale)
    for i in range(out.shape[0]):
        channel = out[i, Channel.INTENSITY].astype(np.float64)
        mask = channel > 0  # intensity is defined on road cells only; keep it there
        if kind == 1:
            channel = ndimage.gaussian_filter(channel, sigma)
        elif kind == 2:
            channel = channel + (channel - ndimage.gaussian_filter(channel, sigma))
        out[i, Channel.INTENSITY] = np.where(mask, np.clip(channel * scale, 0.0, 1.0), 0.0)
    return out
