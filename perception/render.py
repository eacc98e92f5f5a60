"""World states to pictures: the one palette every picture of a state uses (``pwm preview``, ``pwm sample --png``,
the API's ``image/png`` answer), PNG-encoded by Pillow.

Colours: road probability from dark grey (not road) to white (road), road intensity (lane markings) tinted yellow,
unseen cells blue-grey, the ego at the centre red. ``side_by_side`` puts panels next to each other with a gap;
``contact_sheet`` lays out a partial state and its sampled worlds as labelled tiles.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageDraw

from perception.grid import Channel

_UNSEEN_RGB = (70, 80, 110)
_EGO_RGB = (230, 30, 30)
_LABEL_RGB = (255, 80, 80)
_SHEET_RGB = (24, 24, 24)


def world_rgb(
    road: NDArray[np.floating], intensity: NDArray[np.floating], observed: NDArray[np.bool_] | None = None
) -> NDArray[np.uint8]:
    """An (H, W, 3) picture of road probability and intensity; cells outside ``observed`` drawn as unseen."""
    road64 = np.clip(np.asarray(road, dtype=np.float64), 0.0, 1.0)
    grey = 30 + 225 * road64
    rgb = np.stack([grey, grey, grey], axis=-1)
    rgb[..., 2] *= 1.0 - 0.8 * np.clip(np.asarray(intensity, dtype=np.float64), 0.0, 1.0)  # markings turn yellow
    if observed is not None:
        rgb[~observed] = _UNSEEN_RGB
    h, w = road64.shape
    rgb[h // 2 - 1 : h // 2 + 1, w // 2 - 1 : w // 2 + 1] = _EGO_RGB
    return np.clip(rgb, 0, 255).astype(np.uint8)


def state_rgb(state: NDArray[np.floating], scale: int = 1) -> NDArray[np.uint8]:
    """An (H*scale, W*scale, 3) picture of one state (C >= 3, H, W)."""
    rgb = world_rgb(state[Channel.ROAD], state[Channel.INTENSITY], state[Channel.OBSERVED] > 0.5)
    return _upscale(rgb, scale)


def side_by_side(panels: Sequence[NDArray[np.uint8]], gap: int = 4) -> NDArray[np.uint8]:
    """Panels left to right on white, ``gap`` pixels apart, top-aligned."""
    height = max(p.shape[0] for p in panels)
    spacer = np.full((height, gap, 3), 255, dtype=np.uint8)
    pieces: list[NDArray[np.uint8]] = []
    for i, panel in enumerate(panels):
        if i:
            pieces.append(spacer)
        padded = np.full((height, panel.shape[1], 3), 255, dtype=np.uint8)
        padded[: panel.shape[0]] = panel
        pieces.append(padded)
    return np.concatenate(pieces, axis=1)


def contact_sheet(
    state: NDArray[np.floating],
    worlds: NDArray[np.floating],
    columns: int = 4,
    min_tile: int = 128,
    gap: int = 4,
) -> NDArray[np.uint8]:
    """The partial ``state`` (C >= 3, H, W) as the first tile, then every world (n, >= 2, H, W: road, intensity),
    ``columns`` tiles a row, each scaled up to at least ``min_tile`` pixels and labelled."""
    size = state.shape[-1]
    scale = max(1, -(-min_tile // size))
    tiles = [state_rgb(state, scale)]
    tiles += [_upscale(world_rgb(w[0], w[1]), scale) for w in np.asarray(worlds, dtype=np.float32)]
    columns = max(1, min(columns, len(tiles)))
    rows = -(-len(tiles) // columns)
    side = size * scale
    sheet = Image.new("RGB", (columns * side + (columns + 1) * gap, rows * side + (rows + 1) * gap), _SHEET_RGB)
    draw = ImageDraw.Draw(sheet)
    for index, tile in enumerate(tiles):
        x = gap + (index % columns) * (side + gap)
        y = gap + (index // columns) * (side + gap)
        sheet.paste(Image.fromarray(tile), (x, y))
        draw.text((x + 3, y + 2), "input" if index == 0 else f"#{index}", fill=_LABEL_RGB)
    return np.asarray(sheet, dtype=np.uint8)


def png_bytes(rgb: NDArray[np.uint8]) -> bytes:
    """Encode an (H, W, 3) uint8 picture as PNG."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"expected (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    out = io.BytesIO()
    Image.fromarray(rgb).save(out, format="PNG")
    return out.getvalue()


def write_png(path: Path, rgb: NDArray[np.uint8]) -> Path:
    """Write a picture as a PNG file (parent folders created)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(png_bytes(rgb))
    return path


def _upscale(rgb: NDArray[np.uint8], scale: int) -> NDArray[np.uint8]:
    return rgb.repeat(scale, axis=0).repeat(scale, axis=1) if scale > 1 else rgb
