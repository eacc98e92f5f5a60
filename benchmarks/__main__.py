"""Runs every ``benchmarks/bench_*.py`` module (or the ones named), each exposing ``main(quick: bool) -> None``."""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys
import time
from pathlib import Path

import benchmarks
from benchmarks._results import take_figures, write_run


def main() -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__)
    parser.add_argument("names", nargs="*", help="benchmark names (e.g. sim replay); default all")
    parser.add_argument("--quick", action="store_true", help="small sizes, for a smoke run")
    parser.add_argument(
        "--json-out",
        metavar="DIR",
        type=Path,
        default=os.environ.get("PWM_BENCH_JSON_OUT") or None,
        help="also write each benchmark's recorded figures with their provenance to DIR/NAME.json "
        "(benchmarks/results/ is what docs/measurements.md is generated from: python -m benchmarks.measurements)",
    )
    args = parser.parse_args()
    available = sorted(
        m.name[len("bench_") :] for m in pkgutil.iter_modules(benchmarks.__path__) if m.name.startswith("bench_")
    )
    chosen = args.names or available
    unknown = sorted(set(chosen) - set(available))
    if unknown:
        print(f"unknown benchmarks {unknown}; available: {available}", file=sys.stderr)
        return 2
    for name in chosen:
        module = importlib.import_module(f"benchmarks.bench_{name}")
        print(f"=== {name} ({'quick' if args.quick else 'full'})", flush=True)
        start = time.perf_counter()
        take_figures()  # what an imported module recorded before its main ran is no figure of this run
        module.main(quick=args.quick)
        print(f"=== {name} done in {time.perf_counter() - start:.1f} s", flush=True)
        written = write_run(Path(args.json_out), name, args.quick, take_figures()) if args.json_out else None
        if written is not None:
            print(f"=== {name} figures written to {written}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
