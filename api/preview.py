"""A PNG contact sheet of a partial state and its sampled worlds, for people looking at the API in a browser."""

from __future__ import annotations

import io

import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageDraw

from perception.grid import Channel

PNG_MEDIA_TYPE = "image/png"
_MIN_TILE = 128
_GAP = 4
_UNSEEN_RGB = np.array([40, 60, 110], dtype=np.float32)  # unseen cells of the input: dark blue


def _tile(road: NDArray[np.floating], intensity: NDArray[np.floating]) -> NDArray[np.float32]:
    """Road probability as grey (white = road), intensity (lane markings) as yellow on top: (H, W, 3)."""
    grey = np.clip(road, 0, 1)[..., None] * np.array([200, 200, 200], dtype=np.float32)
    marks = np.clip(intensity, 0, 1)[..., None] * np.array([55, 55, -120], dtype=np.float32)
    return np.clip(grey + marks * np.clip(road, 0, 1)[..., None], 0, 255)


def contact_sheet(state: NDArray[np.float32], samples: NDArray[np.floating], columns: int = 4) -> bytes:
    """PNG bytes: the input (unseen cells blue) first, then every sample, ``columns`` tiles per row."""
    size = state.shape[-1]
    scale = max(1, -(-_MIN_TILE // size))
    seen = state[Channel.OBSERVED] >= 0.5
    tiles = [np.where(seen[..., None], _tile(state[Channel.ROAD], state[Channel.INTENSITY]), _UNSEEN_RGB)]
    tiles += [_tile(s[0], s[1]) for s in np.asarray(samples, dtype=np.float32)]
    columns = max(1, min(columns, len(tiles)))
    rows = -(-len(tiles) // columns)
    side = size * scale
    sheet = Image.new("RGB", (columns * side + (columns + 1) * _GAP, rows * side + (rows + 1) * _GAP), (24, 24, 24))
    draw = ImageDraw.Draw(sheet)
    for index, tile in enumerate(tiles):
        image = Image.fromarray(tile.astype(np.uint8), "RGB").resize((side, side), Image.Resampling.NEAREST)
        x = _GAP + (index % columns) * (side + _GAP)
        y = _GAP + (index // columns) * (side + _GAP)
        sheet.paste(image, (x, y))
        draw.text((x + 3, y + 2), "input" if index == 0 else f"#{index}", fill=(255, 80, 80))
    out = io.BytesIO()
    sheet.save(out, format="PNG", optimize=False)
    return out.getvalue()
