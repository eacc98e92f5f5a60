"""The shipped base models (issue 26's acceptance), three parts, each printed beside baselines from the same run:

``served``: ``pwm run`` on an empty data folder as a user starts it (the console script, base models on); seconds
until ``POST /v1/sample`` answers 200, beside the seconds until ``/healthz`` answered (the process start, the
anchor). Target: an answer within 120 s.

``held-out``: the shipped world model on simulated drives whose seeds pretraining never used, one per named style
and one of the family left out of pretraining (``random-holdout``), with ``pwm evaluate --log``'s code: unobserved
mean-of-8 road IoU against "nearest observed cell" fill (floor: +5 points; target: at least 85 and +10), the share
of the gap from mean-of-32 to 100 that best-of-32 closes (target 50 %), and the agreement with the given road on
observed cells (target 97 %).

``labeller``: the shipped road labeller per world (the named styles, the left-out family and a random world
without curbs) against the simulator's labels, beside the geometric classifier (target IoU >= 80); in full mode
also drawn over the real scans of ``../shared/data`` (``docs/base-labeller-real.png``).

``forgetting``: a fresh data folder with the base models; two drives of one style uploaded (one of them in the
validation split), then one continual round run by a real ``pwm worker``; the round's candidate and the base are
scored on the validation drive and the held-out drives: the validation score should rise, the held-out drop by at
most 2 points.

    python -m benchmarks.bench_base [--quick] [served|held-out|labeller|forgetting ...]
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from benchmarks._console import free_port, pwm_script, stop_pwm
from service.base_models import default_base_dir, read_manifest
from service.settings import Settings

HELD_OUT = (("grid", 910_001), ("suburban", 910_002), ("rural", 910_003), ("random-holdout", 910_004))
FORGET_STYLE, FORGET_SEEDS = "suburban", (920_001, 920_002)
N, FINAL_N = 8, 32
SERVED_LIMIT_S = 120.0


def _env(data_dir: Path, **extra: str) -> dict[str, str]:
    return {
        **os.environ,
        "PWM_DATA_DIR": str(data_dir),
        "PWM_BASE_MODELS__ENABLED": "true",
        "PWM_LOG_LEVEL": "WARNING",
        **extra,
    }


def _partial_state() -> bytes:
    from api.npy import encode_npy

    grid = 64
    state = np.full((3, grid, grid), 0.0, np.float32)
    state[0] = 0.5
    rows, cols = np.mgrid[0:grid, 0:grid]
    seen = rows >= grid // 2
    state[0][seen] = np.where(np.abs(cols - grid / 2) < 5, 0.95, 0.05)[seen]
    state[2][seen] = 1.0
    return encode_npy(state.astype(np.float16))


def bench_served(quick: bool) -> None:
    with tempfile.TemporaryDirectory(prefix="pwm-bench-base-") as tmp:
        port = free_port()
        url = f"http://127.0.0.1:{port}"
        started = time.monotonic()
        proc = subprocess.Popen(
            [pwm_script(), "run", "--port", str(port)],
            env=_env(Path(tmp) / "var"),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        health_s = answer_s = None
        body = _partial_state()
        try:
            while time.monotonic() - started < SERVED_LIMIT_S * 3:
                if proc.poll() is not None:
                    raise SystemExit(f"pwm run exited with {proc.returncode}")
                try:
                    if health_s is None and httpx.get(f"{url}/healthz", timeout=2).status_code == 200:
                        health_s = time.monotonic() - started
                    if health_s is not None:
                        r = httpx.post(
                            f"{url}/v1/sample",
                            params={"n": 8, "seed": 1},
                            content=body,
                            headers={"Content-Type": "application/x-npy", "Accept": "application/x-npy"},
                            timeout=30,
                        )
                        if r.status_code == 200:
                            answer_s = time.monotonic() - started
                            models = httpx.get(f"{url}/v1/models", params={"kind": "world-model"}, timeout=10).json()
                            served = [m["version"] for m in models["items"] if m.get("base")]
                            break
                except httpx.TransportError:
                    pass
                time.sleep(0.5)
        finally:
            stop_pwm(proc, timeout_s=60)
    if answer_s is None or health_s is None:
        print(f"served: no answer within {SERVED_LIMIT_S * 3:.0f} s (FAIL)")
        return
    verdict = "PASS" if answer_s <= SERVED_LIMIT_S else "FAIL"
    print(
        f"served: /healthz after {health_s:.1f} s (anchor), first POST /v1/sample 200 after {answer_s:.1f} s "
        f"({answer_s / health_s:.2f}x the anchor), base version {served[0] if served else '?'}; target <= "
        f"{SERVED_LIMIT_S:.0f} s: {verdict}"
    )


def _simulate(path: Path, world: str, seed: int, duration_s: float) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not path.exists():
        subprocess.run(
            [pwm_script(), "simulate", "--out", str(path), "--seed", str(seed), "--world", world, "--duration",
             f"{duration_s:g}"],
            check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
    return path


def held_out_drives(root: Path, duration_s: float) -> dict[str, Path]:
    return {f"{w}-{s}": _simulate(root / f"{w}-{s}.mcap", w, s, duration_s) for w, s in HELD_OUT}


def _row(table: dict[str, Any], row: str, n: int) -> float | None:
    ns, values = list(table["ns"]), table["rows"].get(row)
    if values is None or n not in ns or values[ns.index(n)] is None:
        return None
    return float(values[ns.index(n)])


def score_model(model_dir: Path, drives: dict[str, Path], settings: Settings, max_states: int) -> dict[str, Any]:
    """Unobserved mean/best-of-N, the nearest-observed-cell baseline and observed agreement per drive."""
    from service.evaluation import held_out_states, score_held_out
    from worldmodel.model import WorldModel

    model = WorldModel.load(model_dir, device="cpu")
    scores: dict[str, Any] = {}
    for name, path in drives.items():
        with held_out_states(settings, path, model_dir, model.grid_size, max_states=max_states) as held:
            result = score_held_out(model, held, FINAL_N)
        scores[name] = {
            "mean8": _row(result.table, "mean_unobserved", N),
            "mean32": _row(result.table, "mean_unobserved", FINAL_N),
            "best32": _row(result.table, "best_unobserved", FINAL_N),
            "nearest": _row(result.baselines["nearest_observed"], "mean_unobserved", N),
            "agreement": result.observed_agreement,
            "states": result.states,
        }
    return scores


def _fmt(v: float | None) -> str:
    return f"{v:6.1f}" if v is not None else "   n/a"


def _print_scores(title: str, scores: dict[str, Any]) -> None:
    print(title)
    print(
        f"  {'drive':<24} {'mean-8':>6} {'nearest':>7} {'margin':>6} {'best-32':>7} {'gap closed':>10} {'agree %':>7}"
    )
    for name, s in scores.items():
        margin = s["mean8"] - s["nearest"] if s["mean8"] is not None and s["nearest"] is not None else None
        closed = None
        if s["mean32"] is not None and s["best32"] is not None and s["mean32"] < 100:
            closed = 100.0 * (s["best32"] - s["mean32"]) / (100.0 - s["mean32"])
        floor = margin is not None and margin >= 5
        target = floor and s["mean8"] >= 85 and margin >= 10 and (closed or 0) >= 50 and (s["agreement"] or 0) >= 97
        print(
            f"  {name:<24} {_fmt(s['mean8'])} {_fmt(s['nearest'])} {_fmt(margin)} {_fmt(s['best32']):>7} "
            f"{_fmt(closed):>9}% {_fmt(s['agreement'])}  floor {'PASS' if floor else 'FAIL'}, "
            f"target {'PASS' if target else 'FAIL'}  ({s['states']} states)"
        )


def _base_checkpoint(root: Path) -> tuple[Path, Settings]:
    """The shipped base world model materialised in a scratch data folder (as a start registers it)."""
    from service.base_models import register_base_models
    from service.runtime import open_runtime

    settings = Settings.model_validate({"data_dir": root / "var", "base_models": {"enabled": True}})
    with open_runtime(settings) as rt:
        register_base_models(settings, rt.registry)
        current = rt.registry.current("world-model")
    if current is None:
        raise SystemExit("bench_base: no shipped base world model registered (see the log above)")
    return Path(current.path), settings


def bench_held_out(quick: bool) -> None:
    manifest = read_manifest(default_base_dir())
    entry = manifest.entry("world-model")
    print(f"held-out: base world model {entry.version if entry else '?'} ({entry.preset if entry else '?'})")
    with tempfile.TemporaryDirectory(prefix="pwm-bench-base-") as tmp:
        root = Path(tmp)
        checkpoint, settings = _base_checkpoint(root)
        drives = held_out_drives(root / "drives", 20.0 if quick else 30.0)
        scores = score_model(checkpoint, drives, settings, 16 if quick else 48)
    _print_scores(f"held-out simulated drives, N = {N} and {FINAL_N}:", scores)


def bench_forgetting(quick: bool) -> None:
    from service.embedded import queue_local_log
    from service.runtime import open_runtime

    duration = 20.0 if quick else 30.0
    with tempfile.TemporaryDirectory(prefix="pwm-bench-base-") as tmp:
        root = Path(tmp)
        base_ckpt, settings = _base_checkpoint(root)
        drives = [_simulate(root / f"{FORGET_STYLE}-{s}.mcap", FORGET_STYLE, s, duration) for s in FORGET_SEEDS]
        with open_runtime(settings) as rt:
            queue_local_log(rt, drives[0], split="train")
            queue_local_log(rt, drives[1], split="val")
        env = _env(root / "var", PWM_SCHEDULER__IDLE_TRAINING="false", PWM_SCHEDULER__MIN_NEW_SAMPLES="16")
        started = time.monotonic()
        subprocess.run([pwm_script(), "worker", "--until-idle"], env=env, check=True, stdout=subprocess.DEVNULL)
        round_s = time.monotonic() - started
        with open_runtime(settings) as rt:
            candidates = [m for m in rt.registry.list("world-model") if not m.metrics.get("base")]
        if not candidates:
            print("forgetting: the worker ran no fine-tune round (FAIL)")
            return
        tuned = candidates[0]
        held = held_out_drives(root / "held-out", duration)
        val = {f"validation {drives[1].stem}": drives[1]}
        states = 16 if quick else 48
        before = score_model(base_ckpt, {**val, **held}, settings, states)
        after = score_model(Path(tuned.path), {**val, **held}, settings, states)
    print(f"forgetting: one round ({round_s:.0f} s of `pwm worker --until-idle`), candidate {tuned.version} "
          f"({tuned.status})")  # fmt: skip
    print(f"  {'drive':<32} {'base':>6} {'tuned':>6} {'change':>7}")
    drops = []
    for name in before:
        a, b = before[name]["mean8"], after[name]["mean8"]
        change = b - a if a is not None and b is not None else None
        if change is not None and not name.startswith("validation"):
            drops.append(-change)
        print(f"  {name:<32} {_fmt(a)} {_fmt(b)} {_fmt(change):>7}")
    val_name = next(iter(val))
    rose = (after[val_name]["mean8"] or 0) > (before[val_name]["mean8"] or 0)
    worst = max(drops) if drops else None
    ok = worst is not None and worst <= 2.0
    print(
        f"  validation drive {'rose' if rose else 'did not rise'} ({'PASS' if rose else 'FAIL'}); worst held-out "
        f"drop {_fmt(worst)} points (target <= 2: {'PASS' if ok else 'FAIL'})"
    )


# The labeller's drives: one per named style, the left-out family, and a random world without curbs.
LABELLER_DRIVES = (("grid", 930_001), ("suburban", 930_002), ("rural", 930_003), ("random-holdout", 930_004))


def _curbless_random_seed() -> int:
    """The first seed from 930 100 on whose random world has no curb on its main roads."""
    from sim.randomise import draw_world_params

    for seed in range(930_100, 931_000):
        if draw_world_params("random", seed).roads.main.curb_m == 0.0:
            return seed
    raise SystemExit("bench_base: no curbless random world in 900 seeds")


def bench_labeller(quick: bool) -> None:
    """The shipped road labeller per world, on cells of sweeps against the simulator's labels (target IoU >= 80),
    beside the geometric classifier on the same cells; and over the real scans, drawn to docs/ in full mode."""
    from service.base_models import ROAD_LABELLER
    from worldmodel.road_labeller.labeller import LearnedRoadLabeller
    from worldmodel.road_labeller.training import collect_cells, geometric_scores, predict, score_cells

    base = default_base_dir()
    entry = read_manifest(base).entry(ROAD_LABELLER)
    if entry is None:
        print("labeller: no shipped base road labeller")
        return
    labeller = LearnedRoadLabeller.load(base / ROAD_LABELLER)
    drives = [*LABELLER_DRIVES, ("random", _curbless_random_seed())]
    print(f"labeller: shipped {entry.version}; sweep cells (0.5 m, within 40 m) against the simulator's labels")
    with tempfile.TemporaryDirectory(prefix="pwm-bench-base-") as tmp:
        for world, seed in drives:
            path = _simulate(Path(tmp) / f"{world}-{seed}.mcap", world, seed, 15.0 if quick else 30.0)
            cells = collect_cells(path, every=4)
            learned = score_cells(predict(labeller.net, cells), cells.target, cells.mask)
            geo = geometric_scores(cells)
            note = " (no curbs)" if world == "random" else ""
            print(
                f"  {world + '-' + str(seed) + note:<28} learned IoU {learned.iou:5.1f} (P {learned.precision:5.1f} "
                f"R {learned.recall:5.1f})  geometric {geo.iou:5.1f}  ratio {learned.iou / max(geo.iou, 1e-6):4.2f}x"
                f"  target >= 80: {'PASS' if learned.iou >= 80 else 'FAIL'}"
            )
    from benchmarks.bench_labeller import REAL_DATA, draw_real

    if not quick and REAL_DATA.is_dir():
        out = Path(__file__).resolve().parents[1] / "docs" / "base-labeller-real.png"
        draw_real(labeller, out)
        print(f"  real scans: drew {out}")


PARTS = {
    "served": bench_served,
    "held-out": bench_held_out,
    "labeller": bench_labeller,
    "forgetting": bench_forgetting,
}


def main(quick: bool) -> None:
    chosen = [a for a in sys.argv[1:] if a in PARTS] or list(PARTS)
    for name in chosen:
        PARTS[name](quick)


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)
