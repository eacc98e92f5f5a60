"""The where-next benchmark's learning curves as a PNG on the project's IoU chart frame (``perception.chart``):
each arm's mean over seeds with its min-max band over seeds, against the number of added drives."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from perception.chart import iou_chart

ARMS = (("ranked (where-next)", (30, 80, 200)), ("random", (200, 40, 40)))


def draw_curves(path: Path, ranked: NDArray[np.float64], rand: NDArray[np.float64], title: str) -> None:
    """``ranked`` and ``rand`` are (seeds, drives + 1) held-out scores in IoU points."""
    drives = ranked.shape[1] - 1
    chart = iou_chart(max(1, drives), range(drives + 1), "drives added to the start model's buffer", title, right=210)
    arms = list(zip(ARMS, (ranked, rand), strict=True))
    # Every band before any line: an opaque band drawn after the other arm's line would hide it.
    for (_, colour), scores in arms:
        if len(scores) > 1:
            top = [chart.xy(k, v) for k, v in enumerate(np.nanmax(scores, axis=0))]
            low = [chart.xy(k, v) for k, v in enumerate(np.nanmin(scores, axis=0))]
            pale = tuple(int(255 - (255 - c) * 0.25) for c in colour)
            chart.pen.polygon(top + low[::-1], fill=pale)
    for row, ((label, colour), scores) in enumerate(arms):
        mean = np.nanmean(scores, axis=0)
        points = [chart.xy(k, v) for k, v in enumerate(mean)]
        chart.pen.line(points, fill=colour, width=3)
        for x, y in points:
            chart.pen.ellipse([x - 3, y - 3, x + 3, y + 3], fill=colour)
        chart.legend(row, colour, f"{label} ({mean[-1]:.1f})")
    chart.save(path)
