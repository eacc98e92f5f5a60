"""``pwm predict`` along a simulated drive: states per second, and its cost against ``pwm ingest`` of the same log.

Both commands run as users run them: the ``pwm`` console script in a subprocess, on a temporary data folder,
with the environment ``service.threads.openmp_env`` gives pwm's children (passive OpenMP waits, the settings'
ingestion thread budget) for both alike. Predict needs a model: a one-step ``tiny`` model (``bench_api._train``;
sampling cost does not depend on what the weights learned) registered, hence promoted, in that data folder.
Predict stores nothing in the buffer; every ingest gets a fresh, already migrated data folder of its own, so each
repetition is a first ingestion of the log (not a re-run that skips the samples stored) and no migration is timed.

The perception settings give both commands the same geometry: the model's 64-cell grid, and a stride equal to
predict's ``--every-m``. Predict needs no future window, so it makes more states than ingest (the drive's last
``future_m`` too); the ratio is of wall seconds for the same log, not per state. The anchor is the ingest of the
same log, measured in the same run: the two alternate (A B A B, after one untimed warm-up of each, which also
exports predict's ONNX graph), each repetition is printed and the medians give the ratio predict/ingest in wall
seconds (interpreter start and imports included), besides states/s and frames/s of both and the seconds each
command reports for its own loop. Full: a 30 s drive, N = 16, five repetitions; quick: 10 s, N = 8, three.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from benchmarks._console import pwm_script
from benchmarks.bench_api import _train
from service.runtime import open_runtime
from service.settings import Settings, load_settings
from service.threads import child_environment, openmp_env
from sim.log import SimConfig, simulate_log

EVERY_M = 4.0


@dataclass(frozen=True)
class Run:
    wall_s: float  # around the subprocess: interpreter start, imports, migrations check, the work
    own_s: float  # what the command reports for its own loop
    states: int
    frames: int


def _settings(data: Path) -> tuple[Path, Settings]:
    config = {
        "data_dir": str(data),
        "perception": {"grid_size": 64, "stride_m": EVERY_M},
        "worldmodel": {"preset": "tiny", "device": "cpu"},
    }
    data.mkdir(parents=True)
    path = data / "pwm.yaml"
    path.write_text(yaml.safe_dump(config))
    settings = load_settings(path)
    open_runtime(settings, with_buffer=False).close()  # before the clock: migrations are no part of either cost
    return path, settings


def _promote_tiny(root: Path, settings: Settings) -> str:
    checkpoint, version, preset = _train(root / "model", quick=True)
    with open_runtime(settings, with_buffer=False) as rt:
        status = rt.registry.register("world-model", version, checkpoint, preset).status
    assert status == "promoted", status
    return version


def _timed(command: list[str], env: dict[str, str]) -> tuple[float, dict[str, Any]]:
    with child_environment(env):
        started = time.perf_counter()
        done = subprocess.run(command, capture_output=True, text=True)
        wall = time.perf_counter() - started
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(command[1:4])} exited {done.returncode}: {done.stderr.strip()[-2000:]}")
    return wall, json.loads(done.stdout.strip().splitlines()[-1])


def _predict(config: Path, log: Path, out: Path, n: int, env: dict[str, str]) -> Run:
    command = [pwm_script(), "--config", str(config), "predict", str(log), "--out", str(out), "--n", str(n)]
    wall, summary = _timed([*command, "--every-m", f"{EVERY_M:g}", "--json"], env)
    return Run(wall, float(summary["seconds"]), int(summary["states"]), int(summary["frames_read"]))


def _ingest(root: Path, tag: str, log: Path, env: dict[str, str]) -> Run:
    config, _ = _settings(root / f"ingest-{tag}")
    wall, report = _timed([pwm_script(), "--config", str(config), "ingest", str(log), "--json"], env)
    return Run(wall, float(report["seconds"]), int(report["samples"]), int(report["frames_read"]))


def _line(name: str, run: Run) -> str:
    return (
        f"{name} {run.wall_s:5.1f} s wall ({run.own_s:5.1f} s own), {run.states} states, "
        f"{run.states / run.wall_s:5.2f} states/s, {run.frames / run.wall_s:5.1f} frames/s"
    )


def main(quick: bool) -> None:
    duration, repeats, n = (10.0, 3, 8) if quick else (30.0, 5, 16)
    with tempfile.TemporaryDirectory(prefix="pwm-bench-predict-") as tmp:
        root = Path(tmp)
        config, settings = _settings(root / "var")
        version = _promote_tiny(root, settings)
        log = root / "drive.mcap"
        sim = simulate_log(log, SimConfig(seed=3, world="suburban", duration_s=duration, beams=32, hz=10.0))
        # The same threads for both children: passive waits and the settings' ingestion budget (KISS-ICP and
        # OpenMP); ONNX Runtime sizes its own pool (predict passes no thread count to it).
        env = openmp_env(settings.threads, settings.threads.ingestion)
        print(
            f"log: {sim.frames} frames, {sim.points_per_frame:.0f} points/frame, {sim.path_length_m:.0f} m; model "
            f"tiny {version}, N = {n}, a state every {EVERY_M:g} m; child env {env}; {os.cpu_count()} CPUs",
            flush=True,
        )
        _predict(config, log, root / "warm.mcap", n, env)
        _ingest(root, "warm", log, env)
        predicts, ingests = [], []
        for i in range(repeats):  # A B A B: a noisy machine slows both alike
            predicts.append(_predict(config, log, root / f"pred-{i}.mcap", n, env))
            ingests.append(_ingest(root, str(i), log, env))
            print(
                f"rep {i}: {_line('predict', predicts[-1])} | {_line('ingest', ingests[-1])} | "
                f"predict/ingest {predicts[-1].wall_s / ingests[-1].wall_s:.2f}",
                flush=True,
            )
    p = statistics.median(r.wall_s for r in predicts)
    g = statistics.median(r.wall_s for r in ingests)
    p_own = statistics.median(r.own_s for r in predicts)
    g_own = statistics.median(r.own_s for r in ingests)
    states, frames = predicts[0].states, predicts[0].frames
    samples = ingests[0].states
    print(
        f"median predict {p:.1f} s wall = {states / p:.2f} states/s, {frames / p:.1f} frames/s "
        f"({p_own:.1f} s own: {states / p_own:.2f} states/s)"
    )
    print(
        f"median ingest  {g:.1f} s wall = {samples / g:.2f} states/s, {ingests[0].frames / g:.1f} frames/s "
        f"({g_own:.1f} s own)"
    )
    ratios = [a.wall_s / b.wall_s for a, b in zip(predicts, ingests, strict=True)]
    print(
        f"predict/ingest: {p / g:.2f}x in median wall seconds (per repetition {min(ratios):.2f}-{max(ratios):.2f}), "
        f"{p_own / g_own:.2f}x in the commands' own seconds; {states} states predicted, {samples} ingested"
    )
