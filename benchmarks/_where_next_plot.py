"""The where-next benchmark's learning curves as a PNG (Pillow, the repo's picture library): each arm's mean over
seeds with its min-max band, against the number of added drives."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

ARMS = (("ranked (where-next)", (30, 80, 200)), ("random", (200, 40, 40)))


def draw_curves(path: Path, ranked: NDArray[np.float64], rand: NDArray[np.float64], title: str) -> None:
    """``ranked`` and ``rand`` are (seeds, drives + 1) held-out scores in IoU points."""
    from PIL import Image, ImageDraw, ImageFont

    width, height = 820, 520
    left, right, top, bottom = 60, 200, 40, 60
    image = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(image)
    font = ImageFont.load_default()
    drives = ranked.shape[1] - 1
    both = np.concatenate([ranked, rand])
    lo = max(0.0, np.floor(np.nanmin(both) / 10) * 10 - 5)
    hi = min(100.0, np.ceil(np.nanmax(both) / 10) * 10 + 5)

    def xy(k: float, iou: float) -> tuple[float, float]:
        x = left + (width - left - right) * k / max(1, drives)
        y = height - bottom - (height - top - bottom) * (iou - lo) / max(1e-9, hi - lo)
        return x, y

    for iou in np.arange(np.ceil(lo / 5) * 5, hi + 1e-9, 5):
        _, y = xy(0, iou)
        draw.line([(left, y), (width - right, y)], fill=(228, 228, 228))
        draw.text((left - 30, y - 6), f"{iou:>3.0f}", fill="black", font=font)
    for k in range(drives + 1):
        x, _ = xy(k, lo)
        draw.line([(x, height - bottom), (x, height - bottom + 5)], fill="black")
        draw.text((x - 3, height - bottom + 8), str(k), fill="black", font=font)
    draw.rectangle([left, top, width - right, height - bottom], outline="black")
    draw.text((left + 200, height - 25), "drives added to the start model's buffer", fill="black", font=font)
    draw.text((10, top - 25), title, fill="black", font=font)
    for i, ((label, colour), scores) in enumerate(zip(ARMS, (ranked, rand), strict=True)):
        mean = np.nanmean(scores, axis=0)
        band = [xy(k, v) for k, v in enumerate(np.nanmax(scores, axis=0))]
        band += [xy(k, v) for k, v in reversed(list(enumerate(np.nanmin(scores, axis=0))))]
        pale = tuple(int(255 - (255 - c) * 0.25) for c in colour)
        if len(scores) > 1:
            draw.polygon(band, fill=pale)
        points = [xy(k, v) for k, v in enumerate(mean)]
        draw.line(points, fill=colour, width=3)
        for x, y in points:
            draw.ellipse([x - 3, y - 3, x + 3, y + 3], fill=colour)
        ly = top + 10 + 20 * i
        draw.line([(width - right + 15, ly + 6), (width - right + 45, ly + 6)], fill=colour, width=3)
        draw.text((width - right + 52, ly), f"{label} ({mean[-1]:.1f})", fill="black", font=font)
    path.parent.mkdir(parents=True, exist_ok=True)
    image.save(path)
