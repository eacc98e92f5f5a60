"""Draw the base world model's learning curve from a pretraining run's record and print it as a Markdown table.

    python docs/base_model_figure.py RUN/pretrain.json [docs/base-model-curve.png]

Held-out unobserved mean-of-N road IoU per held-out drive against world-model steps (solid), and each drive's
"nearest observed cell" fill on the same states (a flat line in the same colour: it does not depend on the model).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from PIL import Image, ImageDraw, ImageFont

COLOURS = [(30, 80, 200), (20, 150, 60), (200, 120, 20), (160, 40, 160), (90, 90, 90), (200, 40, 40)]


def draw(record: dict[str, Any], path: Path) -> None:
    curve = record["curve"]
    names = sorted({name for point in curve for name in point["held_out"]})
    width, height = 900, 560
    left, right, top, bottom = 70, 260, 40, 60
    image = Image.new("RGB", (width, height), "white")
    pen = ImageDraw.Draw(image)
    font = ImageFont.load_default()
    x_max = max(p["step"] for p in curve) * 1.05

    def xy(step: float, iou: float) -> tuple[float, float]:
        return (
            left + (width - left - right) * step / x_max,
            height - bottom - (height - top - bottom) * iou / 100.0,
        )

    for iou in range(0, 101, 10):
        _, y = xy(0, iou)
        pen.line([(left, y), (width - right, y)], fill=(225, 225, 225))
        pen.text((left - 30, y - 6), f"{iou:>3d}", fill="black", font=font)
    tick = max(250, int(x_max / 8) // 250 * 250)
    for step in range(0, int(x_max) + 1, tick):
        x, _ = xy(step, 0)
        pen.line([(x, height - bottom), (x, height - bottom + 5)], fill="black")
        pen.text((x - 10, height - bottom + 8), str(step), fill="black", font=font)
    pen.rectangle([left, top, width - right, height - bottom], outline="black")
    pen.text((left + 200, height - 25), "world-model optimiser steps", fill="black", font=font)
    n = record["plan"]["eval_samples"]
    pen.text((10, top - 25), f"held-out road IoU (%) on cells unobserved in the past, mean of {n}", fill="black")
    for i, name in enumerate(names):
        colour = COLOURS[i % len(COLOURS)]
        points = [(p["step"], p["held_out"][name]["unobserved_mean"]) for p in curve if name in p["held_out"]]
        points = [(s, v) for s, v in points if v is not None]
        if len(points) > 1:
            pen.line([xy(s, v) for s, v in points], fill=colour, width=2)
        for s, v in points:
            x, y = xy(s, v)
            pen.ellipse([x - 3, y - 3, x + 3, y + 3], fill=colour)
        nearest = next((p["held_out"][name]["nearest_observed_cell"] for p in reversed(curve)), None)
        if nearest is not None:
            for x0 in range(0, int(x_max), max(1, int(x_max / 60))):  # dashed: the baseline
                x1 = min(x_max, x0 + x_max / 120)
                pen.line([xy(x0, nearest), xy(x1, nearest)], fill=colour, width=1)
        ly = top + 10 + 34 * i
        pen.line([(width - right + 15, ly + 6), (width - right + 45, ly + 6)], fill=colour, width=3)
        last = points[-1][1] if points else None
        pen.text((width - right + 52, ly), f"{name}: {last if last is not None else 'n/a'}", fill="black", font=font)
        pen.text((width - right + 52, ly + 13), f"  dashed: nearest cell {nearest}", fill="black", font=font)
    path.parent.mkdir(parents=True, exist_ok=True)
    image.save(path)


def table(record: dict[str, Any]) -> str:
    curve = record["curve"]
    names = sorted({name for point in curve for name in point["held_out"]})
    head = "| steps | " + " | ".join(names) + " |"
    rows = [head, "|---|" + "---|" * len(names)]
    for point in curve:
        cells = []
        for name in names:
            s = point["held_out"].get(name, {})
            cells.append(f"{s.get('unobserved_mean')} (nearest {s.get('nearest_observed_cell')})")
        rows.append(f"| {point['step']} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def main() -> None:
    record = json.loads(Path(sys.argv[1]).read_text())
    out = Path(sys.argv[2]) if len(sys.argv) > 2 else Path(__file__).with_name("base-model-curve.png")
    draw(record, out)
    print(table(record))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
