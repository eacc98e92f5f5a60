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

from perception.chart import WIDTH, iou_chart

COLOURS = [(30, 80, 200), (20, 150, 60), (200, 120, 20), (160, 40, 160), (90, 90, 90), (200, 40, 40)]


def draw(record: dict[str, Any], path: Path) -> None:
    curve = record["curve"]
    names = sorted({name for point in curve for name in point["held_out"]})
    x_max = max(p["step"] for p in curve) * 1.05
    n = record["plan"]["eval_samples"]
    title = f"held-out road IoU (%) on cells unobserved in the past, mean of {n}"
    tick = max(250, int(x_max / 8) // 250 * 250)
    chart = iou_chart(x_max, range(0, int(x_max) + 1, tick), "world-model optimiser steps", title, right=260)
    pen, xy = chart.pen, chart.xy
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
        last = points[-1][1] if points else None
        ly = chart.legend(i, colour, f"{name}: {last if last is not None else 'n/a'}", spacing=34)
        pen.text(
            (WIDTH - chart.right + 52, ly + 13), f"  dashed: nearest cell {nearest}", fill="black", font=chart.font
        )
    chart.save(path)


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
