"""KISS-ICP tracking across world styles and seeds: does the simulator constrain scan matching everywhere?

One 60 s drive (``bench_sim``) can hide the worlds where ICP loses track: an ego looping a cul-de-sac or a
roundabout in open ground sees too little vertical structure. This survey simulates a 30 s (quick: 12 s), 10 Hz,
32-beam drive per (style, seed), runs KISS-ICP over it (``sim.tracking.track_log``, 1 m voxels) and prints the end
error as a share of the true path per drive, then per style the median, the worst and how many drives stay under
the 1.5 % acceptance line. Two worker processes (this box has two cores).

The anchor is the first drive's KISS-ICP rate in scans/s, measured in the same run; the survey's wall time is
printed against it so slow runs on a loaded box are recognisable.

A second row simulates rolling-shutter drives (``SimConfig.rolling_shutter``: each column fired at its time in the
sweep, a per-point ``t`` field) and tracks each twice, reading the sweeps as rigid clouds and with KISS-ICP's
deskew fed the per-point times; both are measured from frame 2 on (the first sweeps cannot be deskewed) and the
row prints each drive's end error, its share of the path, and the deskewed/raw ratio.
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


ROLLING_ANCHOR_FRAME = 2


def _rolling(style: str, seed: int, duration_s: float) -> tuple[TrackingResult, TrackingResult]:
    """KISS-ICP over one rolling-shutter drive, without and with deskew."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "drive.mcap"
        config = SimConfig(seed=seed, world=style, duration_s=duration_s, beams=32, hz=10.0, rolling_shutter=True)
        simulate_log(path, config)
        raw = track_log(path, deskew=False, anchor_frame=ROLLING_ANCHOR_FRAME)
        return raw, track_log(path, deskew=True, anchor_frame=ROLLING_ANCHOR_FRAME)


def rolling_shutter_row(quick: bool) -> None:
    seeds = range(2) if quick else range(4)
    duration = 12.0 if quick else 30.0
    jobs = [(style, seed) for style in ("grid", "suburban") for seed in seeds]
    with ProcessPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(_rolling, *zip(*jobs, strict=True), [duration] * len(jobs)))
    ratios = []
    for (style, seed), (raw, deskewed) in zip(jobs, results, strict=True):
        ratio = deskewed.end_error_m / max(raw.end_error_m, 1e-9)
        ratios.append(ratio)
        print(
            f"rolling shutter {style:>8} seed {seed}: path {raw.path_length_m:6.1f} m, end error raw "
            f"{raw.end_error_m:5.2f} m = {100 * raw.end_error_fraction:5.2f} %, deskewed {deskewed.end_error_m:5.2f} m "
            f"= {100 * deskewed.end_error_fraction:5.2f} %, ratio {ratio:.2f}"
        )
    raw_total = sum(r.end_error_m for r, _ in results)
    deskewed_total = sum(d.end_error_m for _, d in results)
    print(
        f"rolling shutter: {len(jobs)} drives of {duration:.0f} s, median ratio deskewed/raw {np.median(ratios):.2f}, "
        f"summed end error {deskewed_total:.2f} m vs {raw_total:.2f} m = {deskewed_total / max(raw_total, 1e-9):.2f}x"
    )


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
    rolling_shutter_row(quick)
