"""KISS-ICP tracking across world styles and seeds: does the simulator constrain scan matching everywhere?

One 60 s drive (``bench_sim``) can hide the worlds where ICP loses track: an ego looping a cul-de-sac or a
roundabout in open ground sees too little vertical structure. This survey simulates a 30 s (quick: 12 s), 10 Hz,
32-beam drive per (style, seed), runs KISS-ICP over it (``sim.tracking.track_log``, 1 m voxels) and prints the end
error as a share of the true path per drive, then per style the median, the worst and how many drives stay under
the 1.5 % acceptance line. Two worker processes (this box has two cores).

The anchor is the first drive's KISS-ICP rate in scans/s, measured in the same run; the survey's wall time is
printed against it so slow runs on a loaded box are recognisable.
"""

from __future__ import annotations

import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from sim.log import SimConfig, simulate_log
from sim.tracking import TrackingResult, track_log

STYLES = ("grid", "suburban", "rural")
ACCEPT_FRACTION = 0.015


def _one(style: str, seed: int, duration_s: float) -> TrackingResult:
    """KISS-ICP over one simulated drive of ``style`` and ``seed``."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "drive.mcap"
        simulate_log(path, SimConfig(seed=seed, world=style, duration_s=duration_s, beams=32, hz=10.0))
        return track_log(path)


def main(quick: bool) -> None:
    seeds = range(3) if quick else range(8)
    duration = 12.0 if quick else 30.0
    jobs = [(style, seed) for style in STYLES for seed in seeds]
    started = time.perf_counter()
    with ProcessPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(_one, *zip(*jobs, strict=True), [duration] * len(jobs)))
    wall = time.perf_counter() - started
    for (style, seed), r in zip(jobs, results, strict=True):
        flag = "" if r.end_error_fraction < ACCEPT_FRACTION else "   <-- lost track"
        print(
            f"tracking {style:>8} seed {seed}: path {r.path_length_m:6.1f} m, "
            f"end error {r.end_error_m:6.2f} m = {100 * r.end_error_fraction:6.2f} %{flag}"
        )
    for style in STYLES:
        fracs = np.array([r.end_error_fraction for (s, _), r in zip(jobs, results, strict=True) if s == style])
        ok = int((fracs < ACCEPT_FRACTION).sum())
        print(
            f"tracking {style:>8}: median {100 * np.median(fracs):.2f} %, worst {100 * fracs.max():.2f} %, "
            f"{ok}/{len(fracs)} drives under {100 * ACCEPT_FRACTION:.1f} %"
        )
    anchor = results[0].frames / results[0].seconds
    print(
        f"anchor kiss-icp {anchor:.1f} scans/s on the first drive; survey of {len(jobs)} drives of {duration:.0f} s "
        f"took {wall:.0f} s = {wall * anchor / (len(jobs) * duration * 10):.2f}x the KISS-ICP time of its scans "
        "(two processes)"
    )
