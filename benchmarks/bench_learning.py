"""The learning curve of the real service: held-out road IoU of every world model ``pwm run`` promotes, against
minutes since it started, beside the two trivial baselines on the same states (issue 14's second acceptance).

Drives the service as a user would: ``pwm run`` (the console script) as a subprocess on a fresh data folder
(``PWM_DATA_DIR``) and a free port, so it bootstraps from simulated drives and trains on its own; one held-out
drive simulated with ``pwm simulate`` from a seed the bootstrap never uses; ``GET /v1/models`` /
``GET /v1/models/current`` / ``GET /v1/training`` polled every ``POLL_S`` seconds. Each newly promoted version is
scored with the code ``pwm evaluate --log`` runs (``service.evaluation``) on the same states of the held-out drive,
ingested once: unobserved mean-of-8 and best-of-8 road IoU, the observed agreement and the "nearest observed cell"
and "past only" baselines. Full mode runs 60 minutes of service time (the idle rounds after the first promotion
included), then scores the last model at N = 32 after stopping the service; quick mode runs 15 minutes
(``PWM_BENCH_MINUTES`` sets another window). A window
that ends before the first promotion is extended until it (at most 45 minutes in all), so every run has a row.
The PNG learning curve goes to ``docs/learning-curve.png`` in full mode, to a temporary folder in quick mode.
"""

from __future__ import annotations

import datetime as dt
import os
import signal
import subprocess
import tempfile
import time
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

import httpx

from benchmarks._console import free_port, pwm_script, stop_pwm
from service.embedded import BOOTSTRAP_STYLES
from service.settings import Settings, load_settings

POLL_S = 20.0
N = 8
FINAL_N = 32
FIRST_PROMOTION_LIMIT_MIN = 45.0  # a run with nothing promoted by the end of its window waits this long in all
# The bootstrap simulates seeds 0 .. scheduler.bootstrap_logs - 1: this seed (and so its world) it never sees.
HELD_OUT_SEED = 1014
HELD_OUT_WORLD = "grid"
THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")
REPO = Path(__file__).resolve().parents[1]
FULL_PNG = REPO / "docs" / "learning-curve.png"


@dataclass
class Row:
    minutes: float
    version: str
    mean: float | None
    best: float | None
    agreement: float | None
    nearest: float | None
    past_only: float | None
    gate: float | None  # the service's own validation figure for this version (mean_unobserved@N of its gate)
    reason: str


def _simulate_held_out(path: Path, duration_s: float) -> None:
    # The bootstrap drives' simulator defaults (beams, cars, size), another seed: an unseen world and route.
    cmd = [pwm_script(), "simulate", "--out", str(path), "--seed", str(HELD_OUT_SEED), "--world", HELD_OUT_WORLD]
    subprocess.run([*cmd, "--duration", f"{duration_s:g}"], check=True, stdout=subprocess.DEVNULL)


def _stop(service: subprocess.Popen[bytes], timeout_s: float = 90.0) -> None:
    """SIGTERM (``pwm run`` then stops its worker between steps), wait, and only then kill."""
    if not stop_pwm(service, signal.SIGTERM, timeout_s):
        print(f"  (pwm run did not stop within {timeout_s:.0f} s of SIGTERM: killed)", flush=True)


def _get(client: httpx.Client, path: str) -> Any:
    response = client.get(path, timeout=30.0)
    response.raise_for_status()
    return response.json()


def _promotions(client: httpx.Client) -> list[dict[str, Any]]:
    """Every world-model version promoted so far (retired ones included), in promotion order."""
    items = _get(client, "/v1/models?kind=world-model")["items"]
    return sorted((m for m in items if m.get("promoted_at")), key=lambda m: m["promoted_at"])


def _policy_reason(client: httpx.Client) -> str:
    state = _get(client, "/v1/training")
    policy = state.get("policy") or {}
    active = state.get("active") or {}
    reason = str(policy.get("reason", "-"))
    if active.get("reason"):
        reason += f" [running: {active['reason']}, round {active.get('round')}]"
    return reason


def _gate(model: dict[str, Any]) -> float | None:
    gate = ((model.get("metrics") or {}).get("eval") or {}).get("gate") or {}
    for key, value in gate.items():
        if key.startswith("mean_unobserved@") and isinstance(value, int | float):
            return float(value)
    return None


def _value(table: dict[str, Any], row: str, n: int) -> float | None:
    value = table["rows"][row][table["ns"].index(n)]
    return None if value is None else float(value)


def _cell(value: float | None, width: int = 8) -> str:
    return f"{value:>{width}.1f}" if value is not None else f"{'-':>{width}}"


HEADER = f"{'min':>6} {'version':<14}{'mean8':>8}{'best8':>8}{'agree%':>8}{'nearest':>8}{'past':>8}{'gate':>8}  reason"


def _print_row(row: Row) -> None:
    print(
        f"{row.minutes:>6.1f} {row.version:<14}{_cell(row.mean)}{_cell(row.best)}{_cell(row.agreement)}"
        f"{_cell(row.nearest)}{_cell(row.past_only)}{_cell(row.gate)}  {row.reason}",
        flush=True,
    )


def main(quick: bool) -> None:
    import torch

    # PWM_BENCH_MINUTES overrides the window (e.g. a 40-minute run when an hour is not to be had).
    duration_min = float(os.environ.get("PWM_BENCH_MINUTES", 15.0 if quick else 60.0))
    torch.set_num_threads(1)  # the service's worker trains on these cores: scoring takes one thread only
    tmp = Path(tempfile.mkdtemp(prefix="pwm-learning-"))
    data_dir = tmp / "data"
    held_out = tmp / f"held-out-{HELD_OUT_WORLD}-{HELD_OUT_SEED}.mcap"
    port = free_port()
    # As `make run` starts it: thread counts the caller may have pinned (OMP_NUM_THREADS=1 for this scorer) would
    # otherwise reach the worker, whose budget is left to torch's default.
    env = {k: v for k, v in os.environ.items() if k not in THREAD_ENV} | {"PWM_DATA_DIR": str(data_dir)}
    settings = load_settings(None, data_dir=data_dir)
    sched = settings.scheduler
    print(
        f"service: pwm run on 127.0.0.1:{port}, PWM_DATA_DIR={data_dir} (log {tmp / 'service.log'}); bootstrap: "
        f"{sched.bootstrap_logs} drives of {sched.bootstrap_duration_s:g} s, seeds 0..{sched.bootstrap_logs - 1}, "
        f"styles {', '.join(BOOTSTRAP_STYLES)}",
        flush=True,
    )
    if HELD_OUT_SEED < sched.bootstrap_logs:
        raise SystemExit(f"bench_learning: held-out seed {HELD_OUT_SEED} is one the bootstrap simulates")
    started = time.perf_counter()
    _simulate_held_out(held_out, sched.bootstrap_duration_s)
    print(
        f"held-out drive: {held_out.name} ({HELD_OUT_WORLD}, seed {HELD_OUT_SEED}, {sched.bootstrap_duration_s:g} s) "
        f"simulated in {time.perf_counter() - started:.0f} s; service time: {duration_min:g} min; N = {N}",
        flush=True,
    )

    rows: list[Row] = []
    previous_handler = signal.signal(signal.SIGTERM, _raise_interrupt)
    log_file = (tmp / "service.log").open("wb")
    service = subprocess.Popen(
        [pwm_script(), "run", "--host", "127.0.0.1", "--port", str(port)],
        env=env,
        stdout=log_file,
        stderr=subprocess.STDOUT,
        start_new_session=True,  # Ctrl-C reaches only this process, which stops the service with SIGTERM
    )
    start_wall = dt.datetime.now(dt.UTC)
    start = time.perf_counter()
    final: Any = None
    try:
        with ExitStack() as stack, httpx.Client(base_url=f"http://127.0.0.1:{port}") as client:
            last, held = _follow(rows, client, stack, settings, held_out, service, start, start_wall, duration_min)
            if not quick and last is not None:
                _stop(service)
                final = _score_final(held, last)
    except KeyboardInterrupt:
        print("interrupted: stopping the service", flush=True)
    finally:
        _stop(service)
        log_file.close()
        signal.signal(signal.SIGTERM, previous_handler)
    _summary(rows, final, start_wall)
    png = FULL_PNG if not quick else tmp / "learning-curve.png"
    if rows:
        draw_learning_curve(rows, png, duration_min)
        print(f"learning curve: {png}", flush=True)


def _raise_interrupt(_signum: int, _frame: FrameType | None) -> None:
    raise KeyboardInterrupt


def _follow(
    rows: list[Row],
    client: httpx.Client,
    stack: ExitStack,
    settings: Settings,
    held_out: Path,
    service: subprocess.Popen[bytes],
    start: float,
    start_wall: dt.datetime,
    duration_min: float,
) -> tuple[tuple[str, Path] | None, Any]:
    """Poll until ``duration_min`` of service time; score each new promotion into ``rows`` (kept on Ctrl-C).
    Returns the last scored model's (version, model dir) and the held-out states."""
    from service.evaluation import held_out_states, score_held_out, training_road_labeller
    from service.registry import WORLD_MODEL, resolve_checkpoint
    from service.runtime import open_runtime
    from worldmodel.model import WorldModel

    held: Any = None
    scored: set[str] = set()
    last: tuple[str, Path] | None = None
    up = False
    next_poll = start
    extended = False
    while True:
        elapsed_min = (time.perf_counter() - start) / 60
        if elapsed_min >= duration_min:
            # A run that has promoted nothing yet waits for the first promotion (its time is a figure of its own:
            # the target is 15 min), up to FIRST_PROMOTION_LIMIT_MIN; otherwise the window is over.
            if rows or elapsed_min >= FIRST_PROMOTION_LIMIT_MIN:
                break
            if not extended:
                extended = True
                print(
                    f"  nothing promoted after {duration_min:g} min: waiting for the first promotion "
                    f"(at most {FIRST_PROMOTION_LIMIT_MIN:g} min in all)",
                    flush=True,
                )
        if service.poll() is not None:
            print(f"pwm run exited with code {service.returncode}: see its log", flush=True)
            break
        time.sleep(max(0.0, next_poll - time.perf_counter()))
        next_poll = time.perf_counter() + POLL_S
        try:
            promoted = _promotions(client)
            current = _get(client, "/v1/models/current")
            reason = _policy_reason(client)
        except httpx.TransportError:
            continue  # not listening yet
        if not up:
            up = True
            print(f"  API up after {(time.perf_counter() - start) / 60:.1f} min", flush=True)
            print(HEADER, flush=True)
        served = (current.get("served") or {}).get("version")
        for model in promoted:
            version = model["version"]
            if version in scored:
                continue
            scored.add(version)
            with open_runtime(settings, with_buffer=False) as rt:
                model_dir, _ = resolve_checkpoint(rt.registry, WORLD_MODEL, version)
                labeller = training_road_labeller(settings, rt.registry)
            world_model = WorldModel.load(model_dir, device="cpu")
            if held is None:
                t0 = time.perf_counter()
                held = stack.enter_context(
                    held_out_states(settings, held_out, model_dir, world_model.grid_size, road_labeller=labeller)
                )
                print(
                    f"  held-out states: {len(held.ids)} of {len(held.all_ids)} ({held.config.grid.size} cells over "
                    f"{held.config.grid.extent_m:g} m, past {held.config.past_m:g} m / future "
                    f"{held.config.future_m:g} m, labels: {held.report.labels}), ingested in "
                    f"{time.perf_counter() - t0:.0f} s",
                    flush=True,
                )
            t0 = time.perf_counter()
            result = score_held_out(world_model, held, N, version=version, model_dir=model_dir)
            promoted_at = dt.datetime.fromisoformat(model["promoted_at"].replace("Z", "+00:00"))
            if promoted_at.tzinfo is None:
                promoted_at = promoted_at.replace(tzinfo=dt.UTC)
            row = Row(
                minutes=(promoted_at - start_wall).total_seconds() / 60,
                version=version,
                mean=_value(result.table, "mean_unobserved", N),
                best=_value(result.table, "best_unobserved", N),
                agreement=result.observed_agreement,
                nearest=_value(result.baselines["nearest_observed"], "mean_unobserved", 1),
                past_only=_value(result.baselines["past_only"], "mean_unobserved", 1),
                gate=_gate(model),
                reason=f"{reason} (served {served}; scored in {time.perf_counter() - t0:.0f} s)",
            )
            rows.append(row)
            _print_row(row)
            last = (version, model_dir)
    _refresh_gates(rows, client)
    return last, held


def _refresh_gates(rows: list[Row], client: httpx.Client) -> None:
    """The service's own gate figure of each row: a promotion is seen before its round's evaluation has run."""
    try:
        gates = {m["version"]: _gate(m) for m in _promotions(client)}
    except httpx.HTTPError:
        return
    for row in rows:
        row.gate = gates.get(row.version, row.gate)
    if any(row.gate is not None for row in rows):
        print("the service's gate figure (validation split, mean_unobserved@8) per version: ", end="")
        print(", ".join(f"{row.version} {_cell(row.gate, 0).strip()}" for row in rows), flush=True)


def _score_final(held: Any, last: tuple[str, Path]) -> Any:
    """The last promoted model at N = 32 (the service stopped: the cores are the scorer's)."""
    from service.evaluation import score_held_out
    from service.evaluation_report import render
    from worldmodel.model import WorldModel

    version, model_dir = last
    t0 = time.perf_counter()
    result = score_held_out(WorldModel.load(model_dir, device="cpu"), held, FINAL_N, version=version)
    print(f"final model {version} at N = {FINAL_N} (scored in {time.perf_counter() - t0:.0f} s):", flush=True)
    print(render(result), flush=True)
    return result


def _summary(rows: list[Row], final: Any, start_wall: dt.datetime) -> None:
    if not rows:
        print("no world model was promoted in the run", flush=True)
        return
    first, last = rows[0], rows[-1]
    print(f"first promotion: {first.version} after {first.minutes:.1f} min; {len(rows)} promotions", flush=True)
    if last.mean is not None and last.nearest is not None:
        print(
            f"last model {last.version}: unobserved mean-of-{N} {last.mean:.1f} vs nearest observed cell "
            f"{last.nearest:.1f} (ratio {last.mean / max(last.nearest, 1e-9):.2f}, "
            f"past only {_cell(last.past_only, 0)}), "
            f"best-of-{N} {_cell(last.best, 0)}, observed agreement {_cell(last.agreement, 0)} %",
            flush=True,
        )
    if final is not None and hasattr(final, "table"):
        mean32 = _value(final.table, "mean_unobserved", FINAL_N)
        best32 = _value(final.table, "best_unobserved", FINAL_N)
        if mean32 is not None and best32 is not None and mean32 < 100:
            closed = 100 * (best32 - mean32) / (100 - mean32)
            print(
                f"best-of-{FINAL_N} {best32:.1f} vs mean-of-{FINAL_N} {mean32:.1f}: closes {closed:.0f} % of the gap "
                "to 100 (target: at least 50 %; the paper: 29 %)",
                flush=True,
            )


def draw_learning_curve(rows: list[Row], path: Path, duration_min: float) -> None:
    """IoU (unobserved, mean and best of N) against minutes, the baselines as horizontal lines, with Pillow."""
    from perception.chart import iou_chart

    x_max = max(duration_min, max(r.minutes for r in rows)) * 1.05  # the last point off the frame's edge
    title = f"road IoU (%) on cells unobserved in the past, held-out drive, N = {N}"
    ticks = range(0, int(x_max) + 1, 5 if x_max <= 30 else 10)
    chart = iou_chart(x_max, ticks, "minutes since `pwm run` started", title, right=230)
    draw, xy = chart.pen, chart.xy

    series = [
        ("nearest observed cell", (200, 40, 40), [r.nearest for r in rows], True),
        ("past only", (130, 130, 130), [r.past_only for r in rows], True),
        (f"mean of {N}", (30, 80, 200), [r.mean for r in rows], False),
        (f"best of {N}", (20, 150, 60), [r.best for r in rows], False),
    ]
    for i, (label, colour, values, horizontal) in enumerate(series):
        known = [(r.minutes, v) for r, v in zip(rows, values, strict=True) if v is not None]
        if horizontal and known:
            level = known[-1][1]  # the same states for every version: one value
            draw.line([xy(0, level), xy(x_max, level)], fill=colour, width=2)
        elif known:
            points = [xy(m, v) for m, v in known]
            if len(points) > 1:
                draw.line(points, fill=colour, width=2)
            for x, y in points:
                draw.ellipse([x - 3, y - 3, x + 3, y + 3], fill=colour)
        last = next((v for v in reversed(values) if v is not None), None)
        # The value in the legend: "past only" sits on the frame's bottom edge (0 on unobserved cells).
        chart.legend(i, colour, f"{label} ({_cell(last, 0).strip()})")
    chart.save(path)
