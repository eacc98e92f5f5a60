"""The one renderer of states: palette, layout of contact sheets and side-by-side panels, PNG through Pillow."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from perception.render import contact_sheet, png_bytes, side_by_side, state_rgb, world_rgb


def _state(size: int = 16) -> np.ndarray:
    state = np.zeros((6, size, size), np.float32)
    state[0, :, : size // 2] = 1.0  # road on the left half
    state[2, : size // 2] = 1.0  # the top half observed
    return state


def test_state_colours_road_unseen_and_ego() -> None:
    rgb = state_rgb(_state(), scale=2)
    assert rgb.shape == (32, 32, 3) and rgb.dtype == np.uint8
    assert tuple(rgb[0, 0]) == (255, 255, 255)  # observed road: white
    assert tuple(rgb[0, 31]) == (30, 30, 30)  # observed, not road: dark grey
    assert tuple(rgb[31, 0]) == (70, 80, 110)  # unseen: blue-grey
    assert tuple(rgb[16, 16]) == (230, 30, 30)  # the ego at the centre


def test_intensity_tints_road_yellow() -> None:
    road = np.ones((4, 4))
    intensity = np.ones((4, 4))
    red, green, blue = world_rgb(road, intensity)[0, 0]
    assert (red, green) == (255, 255) and 50 <= blue <= 51  # blue keeps a fifth


def test_contact_sheet_tiles_the_input_then_every_world() -> None:
    worlds = np.zeros((5, 2, 16, 16), np.float32)
    sheet = contact_sheet(_state(), worlds, columns=4, min_tile=64, gap=4)
    assert sheet.shape == (2 * 64 + 3 * 4, 4 * 64 + 5 * 4, 3)  # six tiles in two rows of four
    assert tuple(sheet[4 + 60, 4 + 60]) == (70, 80, 110)  # the input's unseen corner
    assert tuple(sheet[4 + 60, 4 + 64 + 4 + 60]) == (30, 30, 30)  # a world: everything observed, no road


def test_png_round_trips_through_pillow() -> None:
    rgb = side_by_side([state_rgb(_state()), state_rgb(_state())], gap=3)
    assert rgb.shape == (16, 35, 3)
    image = Image.open(io.BytesIO(png_bytes(rgb)))
    assert image.format == "PNG" and image.mode == "RGB"
    assert np.array_equal(np.asarray(image), rgb)
    with pytest.raises(ValueError, match="uint8"):
        png_bytes(rgb.astype(np.float32))
