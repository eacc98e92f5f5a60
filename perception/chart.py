"""Road IoU (%) against a run's progress as a line chart, drawn with Pillow like the project's other pictures.

``iou_chart`` draws what every such curve shares (the white canvas, the plot box, a horizontal grid every 10 %
with its ticks, the x ticks, the axis label and the title) and returns a ``Chart`` whose ``xy`` maps a point to
pixels and whose ``legend`` writes one entry in the right margin; the caller draws its own series on ``pen``.
Used by the learning-curve benchmark and ``docs/base_model_figure.py``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from PIL import Image, ImageDraw, ImageFont

WIDTH, HEIGHT = 900, 560
LEFT, TOP, BOTTOM = 70, 40, 60
GRID_RGB = (225, 225, 225)


@dataclass(frozen=True)
class Chart:
    """A drawn frame: ``pen`` draws on ``image``; x runs from 0 to ``x_max``, y from 0 to 100 (%)."""

    image: Image.Image
    pen: ImageDraw.ImageDraw
    font: ImageFont.ImageFont | ImageFont.FreeTypeFont
    right: int
    x_max: float

    def xy(self, x: float, iou: float) -> tuple[float, float]:
        """The pixel of ``(x, iou)``."""
        return (
            LEFT + (WIDTH - LEFT - self.right) * x / self.x_max,
            HEIGHT - BOTTOM - (HEIGHT - TOP - BOTTOM) * iou / 100.0,
        )

    def legend(self, row: int, colour: tuple[int, int, int], text: str, spacing: int = 20) -> float:
        """Legend entry ``row`` (a stroke in ``colour``, then ``text``) in the right margin; returns its top."""
        y = TOP + 10 + spacing * row
        self.pen.line([(WIDTH - self.right + 15, y + 6), (WIDTH - self.right + 45, y + 6)], fill=colour, width=3)
        self.pen.text((WIDTH - self.right + 52, y), text, fill="black", font=self.font)
        return y

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.image.save(path)


def iou_chart(x_max: float, x_ticks: Iterable[int], x_label: str, title: str, *, right: int) -> Chart:
    """A frame for IoU curves up to ``x_max``, ticked at ``x_ticks``, with ``right`` pixels of legend margin."""
    image = Image.new("RGB", (WIDTH, HEIGHT), "white")
    chart = Chart(image, ImageDraw.Draw(image), ImageFont.load_default(), right, x_max)
    pen, font, box_right, box_bottom = chart.pen, chart.font, WIDTH - right, HEIGHT - BOTTOM
    for iou in range(0, 101, 10):
        _, y = chart.xy(0, iou)
        pen.line([(LEFT, y), (box_right, y)], fill=GRID_RGB)
        pen.text((LEFT - 30, y - 6), f"{iou:>3d}", fill="black", font=font)
    for tick in x_ticks:
        x, _ = chart.xy(tick, 0)
        pen.line([(x, box_bottom), (x, box_bottom + 5)], fill="black")
        pen.text((x - pen.textlength(str(tick), font=font) / 2, box_bottom + 8), str(tick), fill="black", font=font)
    pen.rectangle([LEFT, TOP, box_right, box_bottom], outline="black")
    label_x = LEFT + (box_right - LEFT - pen.textlength(x_label, font=font)) / 2
    pen.text((label_x, HEIGHT - 25), x_label, fill="black", font=font)
    pen.text((10, TOP - 25), title, fill="black")
    return chart
