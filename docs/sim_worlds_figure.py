"""Draw docs/random-worlds.png (see docs/sim-worlds.md): twelve worlds of the ``random`` family (seeds 0..11) in a
3 x 4 grid, each the ground material raster 100 m across around the ego's pose two seconds into its drive (north
up, one pixel per raster cell, building footprints filled in), with that pose's lidar sweep from the world's own
drawn sensor overlaid as points.

Run from the repository root: ``.venv/bin/python docs/sim_worlds_figure.py [--out PNG] [--family random-holdout]``
(about 15 s). Drawn with Pillow, like the project's other pictures (``perception/render.py``), so it needs
nothing beyond the project's own dependencies.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageDraw, ImageFont

from sim.labels import Label
from sim.lidar import LidarCaster
from sim.log import SimConfig
from sim.route import Pose2D, plan_route
from sim.world import World, generate_world

SIZE_M = 300.0  # each world's side: small worlds keep the script quick
HALF_M = 50.0  # the panel shows 100 m x 100 m
AT_S = 2.0  # where along the drive the panel's pose is
TITLE_PX, GAP_PX, LEGEND_PX, HEAD_PX = 40, 10, 40, 34
RGB = tuple[int, int, int]
COLOURS: dict[str, RGB] = {
    "asphalt_new": (43, 43, 46),
    "asphalt_worn": (93, 93, 98),
    "concrete": (185, 180, 168),
    "gravel": (166, 143, 107),
    "grass": (127, 174, 90),
    "dirt": (154, 107, 67),
    "paint": (255, 255, 255),
    "paving": (217, 199, 194),
}
POINT: RGB = (232, 66, 28)
BUILDING: RGB = (126, 138, 170)
EGO: RGB = (31, 95, 255)
TEXT: RGB = (20, 20, 24)


def _font(size: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    return ImageFont.load_default(size=size)


def _sweep(world: World, family: str, seed: int) -> tuple[NDArray[np.float64], NDArray[np.float64], Pose2D, SimConfig]:
    """One sweep at the drive's pose ``AT_S`` s in: each return's offset east and north of the sensor, the pose,
    and the resolved config (the world's drawn sensor)."""
    config = SimConfig(world=family, seed=seed, columns=1024).resolved()
    # The drive's own route stream (as in sim.log.simulate_log), so the pose is where its ego really is.
    route = plan_route(world.network, np.random.default_rng([seed, 10]), AT_S + 5.0, 5.0, 15.0, start_speed=5.0)
    pose = route.pose(AT_S)
    z = float(world.ground_height(np.array([pose.x]), np.array([pose.y]))[0]) + config.sensor_height_m
    caster = LidarCaster(config.lidar(), world.surface, world.scene)
    scan = caster.scan((pose.x, pose.y, z), pose.yaw, np.random.default_rng([seed, 12]))
    c, s = np.cos(pose.yaw), np.sin(pose.yaw)
    x, y = scan.xyz[:, 0].astype(np.float64), scan.xyz[:, 1].astype(np.float64)
    return c * x - s * y, s * x + c * y, pose, config  # the sensor's sway is a fraction of a degree: ignored


def _buildings(rgb: NDArray[np.uint8], world: World, x0: float, y0: float, cell: float) -> NDArray[np.uint8]:
    """The panel with every building footprint filled in (the south-west corner of the panel at x0, y0)."""
    boxes = world.scene.boxes
    side = rgb.shape[0]
    mask = Image.new("L", (side, side), 0)
    draw = ImageDraw.Draw(mask)
    for k in np.flatnonzero(boxes.label == Label.BUILDING):
        c, s = np.cos(boxes.yaw[k]), np.sin(boxes.yaw[k])
        corners = []
        for du, dv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
            x = boxes.cx[k] + c * du * boxes.hx[k] - s * dv * boxes.hy[k]
            y = boxes.cy[k] + s * du * boxes.hx[k] + c * dv * boxes.hy[k]
            corners.append(((x - x0) / cell, side - (y - y0) / cell))
        draw.polygon(corners, fill=255)
    inside = np.asarray(mask) > 0
    out = rgb.copy()
    out[inside] = BUILDING
    return out


def _panel(family: str, seed: int) -> tuple[Image.Image, str]:
    world = generate_world(family, seed, size_m=SIZE_M)
    east, north, pose, config = _sweep(world, family, seed)
    px, py, yaw = pose.x, pose.y, pose.yaw
    surface = world.surface
    if surface.material is None:
        raise RuntimeError("the surface has no material raster")
    cell = surface.cell_m
    side = int(round(2 * HALF_M / cell))
    r0, c0 = int(np.floor((py - HALF_M) / cell)), int(np.floor((px - HALF_M) / cell))
    rows = np.clip(np.arange(r0, r0 + side), 0, surface.shape[0] - 1)
    cols = np.clip(np.arange(c0, c0 + side), 0, surface.shape[1] - 1)
    palette = np.array([COLOURS.get(name, (255, 0, 255)) for name in surface.material_names], dtype=np.uint8)
    rgb = palette[surface.material[np.ix_(rows, cols)]][::-1]  # row 0 is the south edge; images start at the top
    # One sweep as points: pixel of each return, measured from the panel's south-west corner.
    u = np.floor((px + east - c0 * cell) / cell).astype(np.int64)
    v = side - 1 - np.floor((py + north - r0 * cell) / cell).astype(np.int64)
    inside = (u >= 0) & (u < side) & (v >= 0) & (v < side)
    rgb = _buildings(rgb, world, c0 * cell, r0 * cell, cell)
    rgb[v[inside], u[inside]] = (0.3 * rgb[v[inside], u[inside]] + 0.7 * np.array(POINT)).astype(np.uint8)
    image = Image.fromarray(rgb, "RGB")
    draw = ImageDraw.Draw(image)
    ex, ey = (px - c0 * cell) / cell, side - 1 - (py - r0 * cell) / cell
    draw.ellipse((ex - 4, ey - 4, ex + 4, ey + 4), fill=EGO)
    draw.line((ex, ey, ex + 28 * np.cos(yaw), ey - 28 * np.sin(yaw)), fill=EGO, width=3)
    p = world.params
    widths = sorted({e.profile.lane_w for e in world.network.edges if e.profile.lanes >= 2})
    lanes = "single-lane roads" if not widths else f"lanes {widths[0]:.2f}-{widths[-1]:.2f} m"
    if widths and widths[0] == widths[-1]:
        lanes = f"lanes {widths[0]:.2f} m"
    sensor = f"{config.beams} beams at {config.sensor_height_m:.2f} m"
    title = f"seed {seed}: {p.setting}, {p.layout.kind} layout\n{sensor}, {lanes}"
    return image, title


def draw(out: Path, family: str) -> None:
    panels = [_panel(family, seed) for seed in range(12)]
    side = panels[0][0].width
    width = 4 * side + 5 * GAP_PX
    height = HEAD_PX + 3 * (side + TITLE_PX + GAP_PX) + LEGEND_PX
    figure = Image.new("RGB", (width, height), (250, 250, 250))
    draw = ImageDraw.Draw(figure)
    draw.text(
        (GAP_PX, 8),
        f"Twelve worlds of the '{family}' family (seeds 0-11): ground materials 100 m around the ego, north up, "
        "with one lidar sweep",
        fill=TEXT,
        font=_font(17),
    )
    for k, (image, title) in enumerate(panels):
        row, col = divmod(k, 4)
        x = GAP_PX + col * (side + GAP_PX)
        y = HEAD_PX + row * (side + TITLE_PX + GAP_PX)
        draw.multiline_text((x, y + 2), title, fill=TEXT, font=_font(13), spacing=3)
        figure.paste(image, (x, y + TITLE_PX))
    x, y = GAP_PX, height - LEGEND_PX + 10
    legend = [*COLOURS.items(), ("building", BUILDING), ("lidar sweep", POINT), ("ego, heading", EGO)]
    for name, colour in legend:
        draw.rectangle((x, y, x + 16, y + 16), fill=colour, outline=(120, 120, 120))
        label = name.replace("_", " ")
        draw.text((x + 22, y), label, fill=TEXT, font=_font(14))
        x += 30 + int(draw.textlength(label, font=_font(14))) + 18
    figure.save(out, optimize=True)
    print(f"wrote {out}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path(__file__).with_name("random-worlds.png"))
    parser.add_argument("--family", default="random", help="world family or named style (default random)")
    args = parser.parse_args()
    draw(args.out, args.family)


if __name__ == "__main__":
    main()
