"""``pwm sample``: complete worlds for one partial state with a world model."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cli.arguments import add_json
from cli.output import emit
from service.settings import Settings

HELP = "sample complete worlds for one partial state (.npy)"
DESCRIPTION = (
    "Reads a (6, H, W) perception state or a (3, H, W) road/intensity/observed state in [0, 1], "
    "writes (n, 2, H, W) float32 worlds (road probability, intensity) to --out, optionally a PNG contact "
    "sheet (input first, then the samples). Uses the promoted world model unless --model names another, on the "
    "inference backend the settings choose (inference.backend)."
)


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--input", required=True, type=Path, help="partial state, .npy")
    parser.add_argument("-n", type=int, default=32, help="number of worlds (default 32)")
    parser.add_argument("--out", required=True, type=Path, help="where to write the samples, .npy")
    parser.add_argument("--png", type=Path, help="also write a contact sheet PNG")
    parser.add_argument("--model", help="checkpoint folder or registered version (default: promoted)")
    parser.add_argument("--temperature", type=float, default=1.0)
    parser.add_argument("--seed", type=int, help="seed for reproducible samples")
    parser.add_argument("--keep-observed", action="store_true", help="copy observed cells into every sample")
    add_json(parser, "the summary")
    parser.set_defaults(handler=run)


def _load_state(path: Path) -> NDArray[Any]:
    from worldmodel.errors import InvalidStateError

    try:
        return np.asarray(np.load(path, allow_pickle=False))
    except (ValueError, EOFError) as exc:  # not an .npy file, a pickled object array, a torn file
        raise InvalidStateError(f"{path} is not a readable .npy array: {exc}") from None


def run(args: argparse.Namespace, settings: Settings) -> int:
    from perception.render import contact_sheet, write_png
    from service.model_loading import get_inference_config
    from service.registry import WORLD_MODEL, resolve_checkpoint
    from service.runtime import open_runtime
    from worldmodel.inference import load_sampler

    state = _load_state(args.input)
    with open_runtime(settings, with_buffer=False) as rt:
        path, _ = resolve_checkpoint(rt.registry, WORLD_MODEL, args.model)
    model = load_sampler(path, get_inference_config(settings))
    worlds = model.sample(
        state,
        args.n,
        temperature=args.temperature,
        seed=args.seed,
        keep_observed=args.keep_observed,
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.save(args.out, worlds)
    if args.png is not None:
        write_png(args.png, contact_sheet(np.asarray(state, np.float32), worlds, columns=8))
    result = {
        "version": model.version,
        "backend": model.backend,
        "backend_warning": model.backend_warning,
        "n": int(worlds.shape[0]),
        "shape": list(worlds.shape),
        "out": str(args.out),
        "png": str(args.png) if args.png else None,
        "mean_road_fraction": float((worlds[:, 0] > 0.5).mean()),
    }
    emit(result, args.json, f"{worlds.shape[0]} worlds from {model.version} -> {args.out}")
    return 0
