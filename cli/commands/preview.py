"""``pwm preview SAMPLE --png OUT.png``: past and full state of a sample side by side."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from cli.arguments import add_json
from cli.output import emit
from perception.render import side_by_side, state_rgb, write_png
from service.errors import NotFoundError
from service.settings import Settings

HELP = "draw a sample's past and full state side by side as a PNG"
DESCRIPTION = (
    "SAMPLE is a .npz written by `pwm ingest --out-dir` or the id of a sample in the replay buffer. Road "
    "probability runs from dark (not road) to white (road), unseen cells are blue-grey, bright road "
    "intensity is yellow and the ego is the red dot at the centre, heading up."
)


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("sample", metavar="SAMPLE", help="a .npz file or a buffer sample id")
    parser.add_argument("--png", required=True, type=Path, metavar="OUT.png", help="picture to write")
    add_json(parser, "a summary")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    x_past, x_full = _load(args.sample, settings)
    size = x_past.shape[-1]
    scale = max(1, 256 // size)
    write_png(args.png, side_by_side([state_rgb(x_past, scale), state_rgb(x_full, scale)]))
    result = {
        "png": str(args.png),
        "grid_size": size,
        "observed_past": float(np.mean(x_past[2] > 0.5)),
        "observed_full": float(np.mean(x_full[2] > 0.5)),
    }
    emit(
        result,
        args.json,
        f"wrote {args.png}: past | full, {size}x{size}, observed "
        f"{result['observed_past']:.1%} | {result['observed_full']:.1%}",
    )
    return 0


def _load(sample: str, settings: Settings) -> tuple[np.ndarray, np.ndarray]:
    path = Path(sample)
    if path.suffix == ".npz" or path.exists():
        if not path.is_file():
            raise NotFoundError(f"no sample file {path}")
        with np.load(path) as data:
            return data["x_past"], data["x_full"]
    if not sample.isdigit():
        raise NotFoundError(f"{sample!r} is neither a .npz file nor a buffer sample id")
    from service.runtime import open_buffer  # lazy: opening runs migrations

    with open_buffer(settings) as buffer:
        if int(sample) not in set(buffer.ids()):
            raise NotFoundError(f"no sample with id {sample} in the replay buffer")
        batch = buffer.get([int(sample)])
    return batch.x_past[0], batch.x_full[0]
