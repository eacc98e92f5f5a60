"""A top-down picture of a `pwm predict` MCAP, for these docs: `python docs/foxglove/preview.py PRED.mcap OUT.png`.

The Foxglove app is not available where pwm is built, so this draws what its 3D panel would show looking straight
down on the world frame, from the file's own messages: the MCAP is read with the official `mcap` reader and
`mcap_protobuf`'s decoders, every `foxglove.Grid` is placed at its pose with its cell size (nearest cell, as the
panel draws grids) and coloured as `docs/foxglove-layout.json` colours it (turbo on `road` 0-1 and on `road_std`
0-0.5), and the ego poses on `/pwm/tf` are the trajectory. One state (default: the middle one) gets a panel per
grid: x_past (the ROS "map" palette the layout gives `/pwm/map/x_past`: road dark, not road light, unseen
grey-green), the mean, the standard deviation and two sampled worlds. The overview lays the mean grids of all
states along the trajectory, each world point taken from the state whose ego is nearest. The picture's title and
caption say that it is such a rendering, not a Foxglove screenshot.
"""

from __future__ import annotations

import argparse
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from numpy.typing import NDArray
from PIL import Image, ImageDraw, ImageFont

from service.predict_log import METADATA_NAME
from service.prediction_topics import GRID_PREFIX, TF_TOPIC

RGB = tuple[int, int, int]
_BACKGROUND: RGB = (21, 21, 26)  # the 3D panel's dark scene
_FIGURE: RGB = (38, 38, 46)
_TEXT: RGB = (230, 230, 235)
_TRACK: RGB = (255, 255, 255)
_EGO: RGB = (255, 60, 60)
_UNSEEN: RGB = (0x70, 0x89, 0x86)  # the "map" palette's colour for -1 (unknown), as in RViz
_MAP_ALPHA = 0.8  # the layout's alpha for the OccupancyGrid topics
_LEFT, _RIGHT, _TOP, _BOTTOM = 52, 14, 24, 66  # panel margins: tick labels, title, x ticks and colour bar


@dataclass(frozen=True)
class PlacedGrid:
    """One decoded foxglove.Grid: its fields as (rows, columns) arrays, and its origin pose in the world frame."""

    fields: dict[str, NDArray[np.float32]]
    x: float
    y: float
    yaw: float
    cell_m: float

    @property
    def shape(self) -> tuple[int, int]:
        rows, cols = next(iter(self.fields.values())).shape
        return int(rows), int(cols)

    def corners(self) -> NDArray[np.float64]:
        """World (x, y) of the grid's four outer corners, in order around it."""
        rows, cols = self.shape
        gx = np.array([0.0, cols, cols, 0.0]) * self.cell_m
        gy = np.array([0.0, 0.0, rows, rows]) * self.cell_m
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.stack([self.x + c * gx - s * gy, self.y + s * gx + c * gy], axis=1)

    def lookup(
        self, wx: NDArray[np.float64], wy: NDArray[np.float64]
    ) -> tuple[NDArray[np.bool_], NDArray[np.intp], NDArray[np.intp]]:
        """Which world points fall on the grid, and their (row, column): cell (i, j) covers origin + [i, i+1) x
        [j, j+1) cells along the grid's own x and y, as both message types define it."""
        dx, dy = wx - self.x, wy - self.y
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        col = np.floor((c * dx + s * dy) / self.cell_m).astype(np.intp)
        row = np.floor((-s * dx + c * dy) / self.cell_m).astype(np.intp)
        rows, cols = self.shape
        inside = (col >= 0) & (col < cols) & (row >= 0) & (row < rows)
        return inside, np.where(inside, row, 0), np.where(inside, col, 0)


@dataclass(frozen=True)
class Prediction:
    """A prediction MCAP: its metadata record, the ego pose of every state and every state's grids."""

    metadata: dict[str, str]
    poses: NDArray[np.float64]  # (states, 3): x, y, yaw in the world frame
    stamps_ns: list[int]
    grids: dict[str, list[PlacedGrid]]  # grid name (x_past, mean, std, sample_K) -> one per state


def _yaw(q: Any) -> float:
    return float(2.0 * np.arctan2(q.z, q.w))


def decode_grid(msg: Any) -> PlacedGrid:
    """A foxglove.Grid's float32 fields as (rows, columns) arrays, at its pose (planar: z and tilt ignored)."""
    cols = int(msg.column_count)
    rows = len(msg.data) // msg.row_stride
    raw = np.frombuffer(msg.data, np.uint8).reshape(rows, msg.row_stride)
    fields: dict[str, NDArray[np.float32]] = {}
    for field in msg.fields:
        if field.type != field.FLOAT32:
            raise ValueError(f"grid field {field.name!r} is not float32")
        starts = np.arange(cols) * msg.cell_stride + field.offset
        cells = np.stack([raw[:, a : a + 4] for a in starts], axis=1).copy()
        fields[field.name] = cells.view("<f4")[..., 0]
    if msg.cell_size.x != msg.cell_size.y:
        raise ValueError("grids with non-square cells are not drawn")
    p = msg.pose.position
    return PlacedGrid(fields, float(p.x), float(p.y), _yaw(msg.pose.orientation), float(msg.cell_size.x))


def read_prediction(path: Path) -> Prediction:
    """The Foxglove topics of a `pwm predict` MCAP (the ROS copies are the same rasters and are skipped)."""
    with path.open("rb") as stream:
        reader = make_reader(stream, validate_crcs=True, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        if summary is None:
            raise ValueError(f"{path} has no summary section")
        topics = [c.topic for c in summary.channels.values() if c.topic == TF_TOPIC or c.topic.startswith(GRID_PREFIX)]
        metadata: dict[str, str] = {}
        for record in reader.iter_metadata():
            if record.name == METADATA_NAME:
                metadata = dict(record.metadata)
        poses: list[tuple[float, float, float]] = []
        stamps: list[int] = []
        grids: dict[str, list[PlacedGrid]] = {}
        for _, channel, message, decoded in reader.iter_decoded_messages(topics=topics, log_time_order=True):
            if channel.topic == TF_TOPIC:
                t = decoded.translation
                poses.append((float(t.x), float(t.y), _yaw(decoded.rotation)))
                stamps.append(int(message.log_time))
            else:
                grids.setdefault(channel.topic.removeprefix(GRID_PREFIX), []).append(decode_grid(decoded))
    if not poses or any(len(g) != len(poses) for g in grids.values()):
        raise ValueError(f"{path}: expected one message per state on {TF_TOPIC} and every grid topic")
    return Prediction(metadata, np.asarray(poses, np.float64), stamps, grids)


def turbo(values: NDArray[np.floating], lo: float, hi: float) -> NDArray[np.uint8]:
    """Google's turbo colour map (its published polynomial fit), the 3D panel's "turbo", on [lo, hi]."""
    t = np.clip((np.asarray(values, np.float64) - lo) / (hi - lo), 0.0, 1.0)
    r = 0.13572138 + t * (4.61539260 + t * (-42.66032258 + t * (132.13108234 + t * (-152.94239396 + t * 59.28637943))))
    g = 0.09140261 + t * (2.19418839 + t * (4.84296658 + t * (-14.18503333 + t * (4.27729857 + t * 2.82956604))))
    b = 0.10667330 + t * (12.64194608 + t * (-60.58204836 + t * (110.36276771 + t * (-89.90310912 + t * 27.34824973))))
    return (np.clip(np.stack([r, g, b], axis=-1), 0.0, 1.0) * 255).astype(np.uint8)


def map_palette(road: NDArray[np.floating], observed: NDArray[np.floating]) -> NDArray[np.uint8]:
    """x_past as its OccupancyGrid copy shows in the "map" colour mode: value road x 100 from white (0) to black
    (100), unseen (-1) grey-green, at the layout's alpha over the scene."""
    value = np.clip(np.rint(np.asarray(road, np.float64) * 100.0), 0, 100)
    grey = 255.0 - 255.0 * value / 100.0
    rgb = np.stack([grey, grey, grey], axis=-1)
    rgb[np.asarray(observed) < 0.5] = _UNSEEN
    rgb = _MAP_ALPHA * rgb + (1.0 - _MAP_ALPHA) * np.asarray(_BACKGROUND, np.float64)
    return rgb.astype(np.uint8)


@dataclass(frozen=True)
class Colouring:
    """How one grid topic is coloured, and the colour bar that says so."""

    label: str
    lo: float
    hi: float
    occupancy: bool = False  # the "map" palette on road + observed instead of turbo on `field`
    field: str = "road"

    def cells(self, grid: PlacedGrid) -> NDArray[np.uint8]:
        if self.occupancy:
            return map_palette(grid.fields["road"], grid.fields["observed"])
        return turbo(grid.fields[self.field], self.lo, self.hi)


ROAD = Colouring("road probability (turbo)", 0.0, 1.0)
STD = Colouring("road_std (turbo)", 0.0, 0.5, field="road_std")
X_PAST = Colouring("road (ROS map)", 0.0, 1.0, occupancy=True)


@dataclass(frozen=True)
class View:
    """A top-down window on the world frame: x to the right, y up, ``scale`` pixels per metre."""

    x0: float  # world x of the left edge
    y1: float  # world y of the top edge
    scale: float
    width: int
    height: int

    @staticmethod
    def fit(corners: NDArray[np.float64], width: int, height: int, margin_m: float) -> View:
        """The largest scale that shows every (x, y) in ``corners`` plus a margin in a width x height window."""
        lo, hi = corners.min(axis=0) - margin_m, corners.max(axis=0) + margin_m
        span = hi - lo
        scale = float(min(width / span[0], height / span[1]))
        centre = (lo + hi) / 2
        return View(centre[0] - width / 2 / scale, centre[1] + height / 2 / scale, scale, width, height)

    def world(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """World (x, y) of every pixel centre, (height, width) each."""
        u = self.x0 + (np.arange(self.width) + 0.5) / self.scale
        v = self.y1 - (np.arange(self.height) + 0.5) / self.scale
        return np.meshgrid(u, v)

    def pixel(self, x: float, y: float) -> tuple[float, float]:
        return (x - self.x0) * self.scale, (self.y1 - y) * self.scale


def paint(view: View, grids: list[PlacedGrid], colouring: Colouring, owner: NDArray[np.intp] | None = None) -> Any:
    """The window with ``grids`` drawn on the scene; pixel p shows grid ``owner[p]`` (default: the only one)."""
    wx, wy = view.world()
    canvas = np.empty((view.height, view.width, 3), np.uint8)
    canvas[:] = _BACKGROUND
    for k, grid in enumerate(grids):
        inside, rows, cols = grid.lookup(wx, wy)
        if owner is not None:
            inside &= owner == k
        canvas[inside] = colouring.cells(grid)[rows[inside], cols[inside]]
    return Image.fromarray(canvas)


def nearest_state(view: View, grids: list[PlacedGrid], poses: NDArray[np.float64]) -> NDArray[np.intp]:
    """For each pixel, the state whose ego is nearest among those whose grid covers it (-1: none does)."""
    wx, wy = view.world()
    best = np.full(wx.shape, np.inf)
    owner = np.full(wx.shape, -1, np.intp)
    for k, (grid, pose) in enumerate(zip(grids, poses, strict=True)):
        inside, _, _ = grid.lookup(wx, wy)
        dist = np.hypot(wx - pose[0], wy - pose[1])
        closer = inside & (dist < best)
        best[closer], owner[closer] = dist[closer], k
    return owner


def _font(size: int) -> Any:
    try:
        return ImageFont.load_default(size=size)  # Pillow's bundled scalable font: no system font needed
    except (TypeError, OSError):  # a Pillow without FreeType: the fixed bitmap font
        return ImageFont.load_default()


def _step(scale: float, min_px: float = 60.0) -> float:
    """A round tick spacing in metres at least ``min_px`` pixels apart at ``scale`` pixels per metre."""
    for step in (1, 2, 5, 10, 20, 25, 50, 100, 200, 250, 500, 1000, 2000, 5000):
        if step * scale >= min_px:
            return float(step)
    return 10000.0


def draw_overlay(image: Any, view: View, poses: NDArray[np.float64], chosen: int, outline: PlacedGrid | None) -> None:
    """The trajectory of the states' ego poses, a dot per state, the chosen ego as an arrow, its grid outlined."""
    draw = ImageDraw.Draw(image)
    track = [view.pixel(x, y) for x, y, _ in poses]
    if len(track) > 1:
        draw.line(track, fill=_TRACK, width=2)
    for u, v in track:
        draw.ellipse((u - 2, v - 2, u + 2, v + 2), fill=_TRACK)
    if outline is not None:
        corners = [view.pixel(x, y) for x, y in outline.corners()]
        draw.line([*corners, corners[0]], fill=_TRACK, width=1)
    x, y, yaw = poses[chosen]
    tip = view.pixel(x + 4.0 * np.cos(yaw), y + 4.0 * np.sin(yaw))
    base = view.pixel(x, y)
    draw.line([base, tip], fill=_EGO, width=3)
    draw.ellipse((base[0] - 4, base[1] - 4, base[0] + 4, base[1] + 4), fill=_EGO)


def framed(plot: Any, view: View, title: str, colouring: Colouring) -> Any:
    """A plot with its title, world-x ticks below, world-y ticks left (metres) and a colour bar under it."""
    font, small = _font(14), _font(12)
    panel = Image.new("RGB", (plot.width + _LEFT + _RIGHT, plot.height + _TOP + _BOTTOM), _FIGURE)
    panel.paste(plot, (_LEFT, _TOP))
    draw = ImageDraw.Draw(panel)
    draw.text((_LEFT, 4), title, fill=_TEXT, font=font)
    draw.text((_LEFT + plot.width, 6), "world x, y (m)", fill=_TEXT, font=small, anchor="ra")
    x_lo, x_hi = view.x0, view.x0 + view.width / view.scale
    y_lo, y_hi = view.y1 - view.height / view.scale, view.y1
    step = _step(view.scale)
    for tick in np.arange(np.ceil(x_lo / step) * step, x_hi, step):
        u = _LEFT + (tick - x_lo) * view.scale
        draw.line([(u, _TOP + plot.height), (u, _TOP + plot.height + 4)], fill=_TEXT)
        draw.text((u, _TOP + plot.height + 5), f"{tick + 0.0:g}", fill=_TEXT, font=small, anchor="ma")
    for tick in np.arange(np.ceil(y_lo / step) * step, y_hi, step):
        v = _TOP + (y_hi - tick) * view.scale
        draw.line([(_LEFT - 4, v), (_LEFT, v)], fill=_TEXT)
        draw.text((_LEFT - 6, v), f"{tick + 0.0:g}", fill=_TEXT, font=small, anchor="rm")
    bar_top = _TOP + plot.height + 24
    if colouring.occupancy:
        swatch = plot.width // 5  # the bar's left fifth: what an unseen cell looks like, then road 0 to 1
        ramp = np.concatenate([np.zeros(swatch), np.linspace(0.0, 1.0, plot.width - swatch)])[None, :].repeat(10, 0)
        observed = np.ones_like(ramp)
        observed[:, :swatch] = 0.0
        bar = map_palette(ramp, observed)
    else:
        ramp = np.linspace(colouring.lo, colouring.hi, plot.width)[None, :].repeat(10, axis=0)
        bar = turbo(ramp, colouring.lo, colouring.hi)
    panel.paste(Image.fromarray(bar), (_LEFT, bar_top))
    labels: tuple[tuple[float, str], ...]
    if colouring.occupancy:
        labels = ((0.0, "unseen"), (0.2, "0"), (1.0, "1"))
    else:
        labels = ((0.0, f"{colouring.lo:g}"), (1.0, f"{colouring.hi:g}"))
    for at, text in labels:
        anchor = "la" if at < 0.5 else "ra"
        draw.text((_LEFT + at * plot.width, bar_top + 12), text, fill=_TEXT, font=small, anchor=anchor)
    middle = 0.6 if colouring.occupancy else 0.5  # the ramp's middle, right of the unseen swatch
    draw.text((_LEFT + middle * plot.width, bar_top + 12), colouring.label, fill=_TEXT, font=small, anchor="ma")
    return panel


def _state_notes(prediction: Prediction, chosen: int) -> str:
    """What the shown state's grids hold, in figures: how much x_past saw and where the samples spread."""
    observed = prediction.grids["x_past"][chosen].fields["observed"] > 0.5
    std = prediction.grids["std"][chosen].fields["road_std"]
    unseen_std = f"{float(std[~observed].mean()):.3f}" if (~observed).any() else "-"
    seen_std = f"{float(std[observed].mean()):.3f}" if observed.any() else "-"
    return (
        f"State {chosen}: x_past observed {100 * observed.mean():.0f} % of its cells; mean road_std {seen_std} on "
        f"observed cells, {unseen_std} on unseen ones."
    )


def _text_panel(width: int, height: int, text: str) -> Any:
    """A panel of wrapped caption text, for the grid slot the state panels leave free; the font shrinks to fit."""
    panel = Image.new("RGB", (width, height), _FIGURE)
    draw = ImageDraw.Draw(panel)
    for size in (13, 12, 11, 10):
        font = _font(size)
        chars = max(20, int((width - 24) / (0.55 * size)))  # the bundled font averages about 0.55 em a character
        lines = [line for paragraph in text.split("\n") for line in (textwrap.wrap(paragraph, chars) or [""])]
        block = "\n".join(lines)
        box = draw.multiline_textbbox((12, _TOP), block, font=font, spacing=4)
        if box[2] <= width - 6 and box[3] <= height - 6:
            break
    draw.multiline_text((12, _TOP), block, fill=_TEXT, font=font, spacing=4)
    return panel


def render(prediction: Prediction, source: str, chosen: int | None = None, panel_px: int = 250, shown: int = 2) -> Any:
    """The whole picture: a title, the overview of all states' means left, the chosen state's grids right."""
    states = len(prediction.poses)
    chosen = states // 2 if chosen is None else chosen
    if not 0 <= chosen < states:
        raise ValueError(f"--state must be in 0..{states - 1}, got {chosen}")
    samples = sorted((n for n in prediction.grids if n.startswith("sample_")), key=lambda n: int(n.split("_")[1]))
    names = [("x_past", X_PAST), ("mean", ROAD), ("std", STD), *((n, ROAD) for n in samples[:shown])]
    here = prediction.grids["mean"][chosen]
    state_view = View.fit(here.corners(), panel_px, panel_px, margin_m=2.0)
    panels = []
    for name, colouring in names:
        plot = paint(state_view, [prediction.grids[name][chosen]], colouring)
        draw_overlay(plot, state_view, prediction.poses, chosen, None)
        panels.append(framed(plot, state_view, f"/pwm/grid/{name}", colouring))
    cell_w, cell_h = panels[0].width, panels[0].height
    columns = 3
    rows = -(-(len(panels) + 1) // columns)  # one slot more: the caption
    meta = prediction.metadata
    caption = (
        "Not a Foxglove screenshot: the MCAP's foxglove.Grid and FrameTransform messages drawn top-down on the "
        "world frame as the 3D panel shows them from above (x right, y up, metres), each grid at its pose and cell "
        "size.\n"
        f"White: the ego poses on /pwm/tf, one per state. Red: state {chosen}'s ego and heading (its grid outlined "
        "on the overview).\n"
        "Colours as docs/foxglove-layout.json sets them: turbo on road 0-1 and on road_std 0-0.5; x_past in the ROS "
        "map palette of its /pwm/map copy.\n" + _state_notes(prediction, chosen)
    )
    panels.append(_text_panel(cell_w, cell_h, caption))
    means = prediction.grids["mean"]
    every_corner = np.concatenate([g.corners() for g in means])
    span = np.ptp(every_corner, axis=0) + 4.0
    plot_h = rows * cell_h - _TOP - _BOTTOM
    plot_w = int(np.clip(plot_h * span[0] / span[1], 2 * panel_px, 5 * panel_px))
    overview_view = View.fit(every_corner, plot_w, plot_h, margin_m=2.0)
    owner = nearest_state(overview_view, means, prediction.poses)
    overview_plot = paint(overview_view, means, ROAD, owner)
    draw_overlay(overview_plot, overview_view, prediction.poses, chosen, here)
    overview = framed(overview_plot, overview_view, f"/pwm/grid/mean, all {states} states (nearest ego)", ROAD)
    seconds = (prediction.stamps_ns[chosen] - prediction.stamps_ns[0]) / 1e9
    lines = [
        f"{source}: the foxglove.Grid messages of a pwm predict MCAP, rendered by docs/foxglove/preview.py "
        "(not a Foxglove screenshot)",
        f"input {meta.get('log', '?')}, model {meta.get('version', '?')}: N = {meta.get('n_samples', '?')} worlds "
        f"per state, a state every {meta.get('every_m', '?')} m, {states} states; right: state {chosen} "
        f"({seconds:.1f} s after state 0)",
    ]
    head = 52
    figure = Image.new("RGB", (overview.width + columns * cell_w, head + rows * cell_h), _FIGURE)
    draw = ImageDraw.Draw(figure)
    for k, line in enumerate(lines):
        draw.text((10, 6 + 21 * k), line, fill=_TEXT, font=_font(15))
    figure.paste(overview, (0, head))
    for k, panel in enumerate(panels):
        figure.paste(panel, (overview.width + (k % columns) * cell_w, head + (k // columns) * cell_h))
    return figure


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mcap", type=Path, help="an MCAP that `pwm predict` wrote")
    parser.add_argument("png", type=Path, help="the picture to write")
    parser.add_argument("--state", type=int, default=None, help="the state to show grid by grid (default: middle)")
    parser.add_argument("--panel-px", type=int, default=250, help="side of each state panel in pixels")
    args = parser.parse_args(argv)
    prediction = read_prediction(args.mcap)
    figure = render(prediction, args.mcap.name, args.state, args.panel_px)
    args.png.parent.mkdir(parents=True, exist_ok=True)
    # 256 colours: turbo and the text survive it, and the PNG stays small enough for a README.
    figure.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(args.png, optimize=True)
    sys.stdout.write(f"{args.png}: {figure.width}x{figure.height}, {args.png.stat().st_size} bytes\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
