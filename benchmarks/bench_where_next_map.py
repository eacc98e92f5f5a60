"""The where-next map's cost: the map job on a buffer of 10 simulated logs against a continual round's time, and
the answer time of ``GET /v1/where-next`` and ``pwm where-next`` from the stored map (issue 28's acceptance lines).

One run: 10 simulated drives are ingested by the real worker; one continual round (pseudo-gt, fine-tune,
evaluate: the service's own jobs, run one at a time by that worker and timed each) promotes a candidate; the
where-next job that promotion queues runs next, on the same worker, timed the same way (target: under 10 % of the
round). Then ``pwm serve`` runs in its own process and an httpx client asks ``GET /v1/where-next?top=10`` over
real HTTP (stored tiles; and ``tile_m`` at twice the stored size, which merges every tile), alternating with
``/healthz`` as the floor of one HTTP answer on this machine (target: p95 under 200 ms). ``pwm where-next --top 10
--json`` is timed twice: the whole process as a user types it (interpreter start and imports included) and the
command's answer inside one process (``cli.main``: settings, database, query, printing), which is what the stored
map costs.

Full mode: the service's default round and map settings (``scheduler.*``, ``where_next.*``) over the shipped
base model, 30 s drives (the bootstrap's length). Quick: the tiny preset trained from scratch by the round, short
rounds, 8 s drives. ``promotion_margin`` is 1 (100 IoU points) in both, so the candidate is promoted and the map
job runs: the gate's decision does not change what either job costs.

    python -m benchmarks where_next_map [--quick]
"""

from __future__ import annotations

import contextlib
import io
import statistics
import subprocess
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import yaml

from benchmarks._console import pwm_script
from benchmarks._results import record
from benchmarks.bench_api import serve_process
from service.jobs import JobKind

LOGS = 10
ROUND_KINDS = (JobKind.PSEUDO_GT, JobKind.FINE_TUNE, JobKind.EVALUATE)
MAP_SHARE_TARGET = 0.10
ANSWER_TARGET_MS = 200.0


@dataclass(frozen=True)
class Plan:
    duration_s: float
    sim: dict[str, Any]
    settings: dict[str, Any]
    http_reps: int
    cli_reps: int
    process_reps: int


_SMALL_PERCEPTION = {"grid_size": 64, "past_m": 20.0, "future_m": 20.0, "memory_m": 60.0, "stride_m": 2.0}
QUICK = Plan(
    8.0,
    {"beams": 16, "columns": 720, "moving_cars": 2, "size_m": 300.0},
    {
        "base_models": {"enabled": False},
        "perception": _SMALL_PERCEPTION,
        "worldmodel": {"preset": "tiny", "batch_size": 4, "device": "cpu"},
        "scheduler": {
            "bootstrap_steps": 20,
            "stage1_steps_per_round": 4,
            "eval_samples": 4,
            "eval_max_states": 8,
        },
        "pseudo_gt": {"mode_score_states": 4, "structure_batch": 4, "texture_batch": 4, "regenerate_batch": 8},
        "where_next": {"states_per_log": 4, "samples": 4},
    },
    http_reps=40,
    cli_reps=10,
    process_reps=3,
)
FULL = Plan(30.0, {}, {"worldmodel": {"device": "cpu"}}, http_reps=300, cli_reps=40, process_reps=10)


@dataclass
class JobTimes:
    seconds: dict[str, float] = field(default_factory=dict)
    results: dict[str, dict[str, Any]] = field(default_factory=dict)

    def add(self, kind: str, seconds: float, result: dict[str, Any]) -> None:
        self.seconds[kind] = self.seconds.get(kind, 0.0) + seconds
        self.results[kind] = result


def _config(root: Path, plan: Plan) -> Path:
    base = {
        "data_dir": str(root / "var"),
        "database_url": f"sqlite:///{root / 'var' / 'pwm.db'}",
        "log_level": "WARNING",
        "road_labeller": {"mode": "geometric"},  # no labeller jobs between the round's: they are not a round's cost
        **plan.settings,
    }
    base["scheduler"] = {**base.get("scheduler", {}), "enabled": False, "promotion_margin": 1.0}
    path = root / "pwm.yaml"
    path.write_text(yaml.safe_dump(base))
    return path


def _run_jobs(worker: Any, times: JobTimes) -> None:
    """Every queued job, one at a time, each timed from claim to end."""
    while True:
        started = time.perf_counter()
        job = worker.run_once()
        if job is None:
            return
        if job.status != "done":
            raise SystemExit(f"bench_where_next_map: {job.kind} job {job.id} ended {job.status}: {job.error}")
        times.add(job.kind, time.perf_counter() - started, job.result)


def _buffer_and_round(root: Path, plan: Plan, config: Path) -> JobTimes:
    """10 simulated drives ingested, one round, and the map job its promotion queued, all by the real worker."""
    from replay.buffer import assign_split
    from service.assembly import build_worker
    from service.embedded import queue_local_log
    from service.ingestion import file_sha256
    from service.scheduler import ContinualPolicy
    from service.settings import load_settings
    from sim.log import SimConfig, simulate_log

    settings = load_settings(config)
    styles = ("suburban", "grid", "rural")
    paths = []
    started = time.perf_counter()
    for seed in range(LOGS):
        path = root / f"drive-{seed}.mcap"
        simulate_log(path, SimConfig(seed=seed, world=styles[seed % 3], duration_s=plan.duration_s, **plan.sim))
        paths.append(path)
    print(f"  {LOGS} drives simulated in {time.perf_counter() - started:.0f} s", flush=True)
    worker, rt = build_worker(settings, name="bench-where-next", policy=False)
    times = JobTimes()
    try:
        digests = [file_sha256(p) for p in paths]
        splits = [assign_split(d, settings.replay.val_fraction, settings.replay.seed) for d in digests]
        if "val" not in splits:
            splits[-1] = "val"  # the round's gate needs validation states, as the bootstrap ensures
        for path, split, digest in zip(paths, splits, digests, strict=True):
            queue_local_log(rt, path, split=split, sha256=digest)
        _run_jobs(worker, times)
        stats = rt.buffer.stats()
        print(f"  buffer: {stats.logs} logs, {stats.samples} states ({splits.count('val')} val logs)", flush=True)
        ContinualPolicy(rt.factory, rt.queue, settings.scheduler).trigger("where-next map benchmark")
        _run_jobs(worker, times)
    finally:
        rt.close()
    if JobKind.WHERE_NEXT not in times.seconds:
        raise SystemExit(f"bench_where_next_map: the round promoted nothing, so no map job ran: {times.results}")
    return times


def _percentiles(values: list[float]) -> tuple[float, float]:
    p50, p95 = np.percentile(values, [50, 95])
    return float(p50), float(p95)


def _http_times(url: str, reps: int) -> dict[str, list[float]]:
    """Milliseconds per answer of each request, alternating so all see the same load."""
    with httpx.Client(base_url=url, timeout=60) as http:
        stored_m = float(http.get("/v1/where-next", params={"top": 1}).raise_for_status().json()["tile_m"])
        calls: dict[str, Callable[[], httpx.Response]] = {
            "GET /v1/where-next?top=10": lambda: http.get("/v1/where-next", params={"top": 10}),
            f"GET /v1/where-next?top=10&tile_m={2 * stored_m:g}": lambda: http.get(
                "/v1/where-next", params={"top": 10, "tile_m": 2 * stored_m}
            ),
            "GET /healthz (floor)": lambda: http.get("/healthz"),
        }
        for call in calls.values():
            call().raise_for_status()  # warm: connection open, caches filled
        times: dict[str, list[float]] = {name: [] for name in calls}
        for _ in range(reps):
            for name, call in calls.items():
                started = time.perf_counter()
                call().raise_for_status()
                times[name].append((time.perf_counter() - started) * 1000.0)
    return times


def _cli_in_process_ms(config: Path, reps: int) -> list[float]:
    """``pwm where-next --top 10 --json`` through ``cli.main`` in this process (imports already done)."""
    from cli import main

    argv = ["--config", str(config), "where-next", "--top", "10", "--json"]
    out: list[float] = []
    for i in range(reps + 1):
        sink = io.StringIO()
        started = time.perf_counter()
        with contextlib.redirect_stdout(sink):
            code = main(argv)
        elapsed = (time.perf_counter() - started) * 1000.0
        if code != 0 or '"places"' not in sink.getvalue():
            raise SystemExit(f"bench_where_next_map: pwm where-next exited {code}")
        if i:  # the first call pays the command's lazy imports once
            out.append(elapsed)
    return out


def _cli_process_ms(config: Path, reps: int) -> list[float]:
    command = [pwm_script(), "--config", str(config), "where-next", "--top", "10", "--json"]
    out: list[float] = []
    for _ in range(reps):
        started = time.perf_counter()
        subprocess.run(command, check=True, capture_output=True)
        out.append((time.perf_counter() - started) * 1000.0)
    return out


def _report_answer(name: str, values: list[float], floor: float | None, note: str) -> None:
    p50, p95 = _percentiles(values)
    verdict = "PASS" if p95 < ANSWER_TARGET_MS else "FAIL"
    floor_text = f", {p50 / floor:.1f}x the /healthz p50" if floor else ""
    print(f"  {name:<44} p50 {p50:8.1f} ms  p95 {p95:8.1f} ms  ({len(values)} answers{floor_text}) {verdict}")
    record(f"{name} p50", p50, "ms", baseline="/healthz p50 (same run)", baseline_value=floor, note=note)
    record(f"{name} p95", p95, "ms", baseline="target", baseline_value=ANSWER_TARGET_MS, note=note)


def main(quick: bool) -> None:
    plan = QUICK if quick else FULL
    with tempfile.TemporaryDirectory(prefix="pwm-where-next-map-") as tmp:
        root = Path(tmp)
        config = _config(root, plan)
        times = _buffer_and_round(root, plan, config)
        round_s = sum(times.seconds[k] for k in ROUND_KINDS)
        map_s = times.seconds[JobKind.WHERE_NEXT]
        summary = times.results[JobKind.WHERE_NEXT]
        share = map_s / round_s
        print("  continual round: " + ", ".join(f"{k} {times.seconds[k]:.1f} s" for k in ROUND_KINDS))
        print(
            f"  map job on {summary['logs']} logs ({summary['states']} states, {summary['tiles']} tiles): "
            f"{map_s:.1f} s = {100 * share:.1f} % of the round's {round_s:.1f} s "
            f"(target < {100 * MAP_SHARE_TARGET:.0f} %) {'PASS' if share < MAP_SHARE_TARGET else 'FAIL'}",
            flush=True,
        )
        record(
            f"where-next map job, {summary['logs']} logs",
            map_s,
            "s",
            baseline="continual round (same run)",
            baseline_value=round_s,
            note=f"{summary['states']} states; target ratio < {MAP_SHARE_TARGET}",
        )
        with serve_process(root / "var", extra_env={"PWM_CONFIG": str(config)}) as (url, _):
            http = _http_times(url, plan.http_reps)
        floor = statistics.median(http.pop("GET /healthz (floor)"))
        print(f"  {'GET /healthz (floor of one HTTP answer)':<44} p50 {floor:8.1f} ms")
        for name, values in http.items():
            _report_answer(name, values, floor, "real HTTP to pwm serve in its own process")
        _report_answer(
            "pwm where-next --top 10 --json (cli.main)",
            _cli_in_process_ms(config, plan.cli_reps),
            floor,
            "in one process: settings, database, query, output",
        )
        _report_answer(
            "pwm where-next --top 10 --json (whole process)",
            _cli_process_ms(config, plan.process_reps),
            floor,
            "interpreter start and imports included",
        )
