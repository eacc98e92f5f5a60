"""World states to PNG pictures without an imaging library (zlib + struct, RGB, 8 bit).

Colours: road probability from dark grey (not road) to white (road), unseen cells in blue-grey, road intensity
tinted yellow, the ego at the centre marked red. ``side_by_side`` puts panels next to each other with a gap.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from perception.grid import Channel

_UNSEEN_RGB = np.array([70, 80, 110], dtype=np.float64)


def state_rgb(state: NDArray[np.float32], scale: int = 1) -> NDArray[np.uint8]:
    """An (H*scale, W*scale, 3) picture of one state (6, H, W)."""
    road = np.clip(state[Channel.ROAD].astype(np.float64), 0.0, 1.0)
    observed = state[Channel.OBSERVED] > 0.5
    grey = 30 + 225 * road
    rgb = np.stack([grey, grey, grey], axis=-1)
    intensity = np.clip(state[Channel.INTENSITY].astype(np.float64), 0.0, 1.0)
    rgb[..., 2] *= 1.0 - 0.8 * intensity  # bright markings turn yellow
    rgb[~observed] = _UNSEEN_RGB
    h, w = road.shape
    rgb[h // 2 - 1 : h // 2 + 1, w // 2 - 1 : w // 2 + 1] = (230, 30, 30)
    if scale > 1:
        rgb = rgb.repeat(scale, axis=0).repeat(scale, axis=1)
    return np.clip(rgb, 0, 255).astype(np.uint8)


def side_by_side(panels: Sequence[NDArray[np.uint8]], gap: int = 4) -> NDArray[np.uint8]:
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


def png_bytes(rgb: NDArray[np.uint8]) -> bytes:
    """Encode an (H, W, 3) uint8 image as PNG (filter 0 on every row)."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"expected (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    h, w, _ = rgb.shape
    raw = np.concatenate([np.zeros((h, 1), dtype=np.uint8), rgb.reshape(h, w * 3)], axis=1).tobytes()

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")


def write_png(path: Path, rgb: NDArray[np.uint8]) -> Path:
    path.write_bytes(png_bytes(rgb))
    return path
