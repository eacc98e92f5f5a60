"""Forgetting with and without replay.

Train the world model on drives from one kind of world (a Manhattan grid), then fine-tune it on drives from
another (curvy suburbs) in two arms from the same checkpoint: with replay (each batch half new suburban samples,
half replayed from the whole buffer) and without (new samples only). Every few steps both arms are scored on
held-out drives of each world (never in the buffer), so the curves show how much of the first world each arm keeps.

The anchor measured in the same run is the first-world IoU right after phase 1; the figure of merit is each arm's
retention ratio against it (target with replay: at least 0.9).

    python -m benchmarks forgetting [--quick]
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from perception.ingest import ingest_log
from replay.queries import BEFORE_FIRST_SEQ, new_sample_ids, newest_seq
from service.continual import ReplayMixSource, score_states
from service.ingestion import get_ingest_config, ingest_into_buffer
from service.runtime import open_runtime
from service.settings import Settings, load_settings
from service.training import augmentation
from sim.log import SimConfig, simulate_log
from worldmodel.model import WorldModel
from worldmodel.train import TrainConfig, train_world_model


@dataclass(frozen=True)
class Plan:
    preset: str
    drives_per_world: int
    duration_s: float
    beams: int
    phase1_steps: int
    phase2_steps: int
    curve_every: int
    eval_states: int
    eval_samples: int


QUICK = Plan("tiny", 2, 10.0, 16, 60, 60, 20, 8, 4)
FULL = Plan("bev64-cpu", 3, 30.0, 32, 400, 300, 100, 32, 8)
METRICS = ("mean_all", "mean_unobserved")


def _settings(root: Path, plan: Plan) -> Settings:
    return load_settings(
        data_dir=root / "var",
        perception={"grid_size": 64, "past_m": 30.0, "future_m": 30.0, "stride_m": 2.0},
        replay={"val_fraction": 0.0},  # every buffered drive trains; evaluation uses separate held-out drives
        scheduler={"enabled": False},  # phases train directly: no continual-learning round to promote
        worldmodel={"preset": plan.preset, "batch_size": 8},
    )


def _drive(root: Path, world: str, seed: int, plan: Plan) -> Path:
    path = root / f"{world}-{seed}.mcap"
    simulate_log(path, SimConfig(seed=seed, world=world, duration_s=plan.duration_s, beams=plan.beams))
    return path


def _held_out(path: Path, settings: Settings, limit: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    run = ingest_log(path, get_ingest_config(settings))
    with run:
        samples = list(run)
    picks = np.linspace(0, len(samples) - 1, min(limit, len(samples))).round().astype(int)
    past = np.stack([samples[i].x_past for i in picks]).astype(np.float32)
    full = np.stack([samples[i].x_full for i in picks]).astype(np.float32)
    return past, full


def _score(checkpoint: Path, held: dict[str, Any], plan: Plan) -> dict[str, float | None]:
    model = WorldModel.load(checkpoint, device="cpu")
    out: dict[str, float | None] = {}
    for world, (past, full) in held.items():
        table = score_states(model, past, full, plan.eval_samples, seed=0)
        for metric in METRICS:
            out[f"{world}/{metric}"] = table.value(metric, plan.eval_samples)
    return out


def _config(plan: Plan, steps: int, seed: int, lr: float) -> TrainConfig:
    return TrainConfig(
        preset=plan.preset, steps=steps, batch_size=8, lr=lr, warmup_steps=min(100, steps // 10), seed=seed,
        device="auto", checkpoint_every=0,
    )  # fmt: skip


def main(quick: bool) -> None:
    plan = QUICK if quick else FULL
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="pwm-forgetting-") as tmp:
        root = Path(tmp)
        settings = _settings(root, plan)
        rt = open_runtime(settings)
        augment = augmentation(settings)
        held: dict[str, Any] = {}
        seqs: dict[str, tuple[int, int]] = {}
        for w_index, world in enumerate(("grid", "suburban")):
            before = newest_seq(rt.factory)
            for i in range(plan.drives_per_world):
                report = ingest_into_buffer(_drive(root, world, 100 * w_index + i, plan), rt.buffer, settings)
                print(f"  {world} drive {i}: {report.samples} samples, {report.path_length_m:.0f} m", flush=True)
            seqs[world] = (before, newest_seq(rt.factory))
            held[world] = _held_out(_drive(root, world, 100 * w_index + 50, plan), settings, plan.eval_states)
        print(f"  data ready in {time.perf_counter() - started:.0f} s", flush=True)

        grid_ids = new_sample_ids(rt.factory, BEFORE_FIRST_SEQ, seqs["grid"][1])
        phase1 = train_world_model(
            ReplayMixSource(rt.buffer, grid_ids, new_fraction=1.0, seed=1, augment=augment),
            _config(plan, plan.phase1_steps, seed=1, lr=settings.worldmodel.lr),
            root / "phase1",
        )
        assert phase1.checkpoint is not None
        anchor = _score(phase1.checkpoint, held, plan)
        print(f"  phase 1 (grid only, {plan.phase1_steps} steps, {phase1.steps_per_s:.2f} steps/s): {anchor}")

        suburb_ids = new_sample_ids(rt.factory, *seqs["suburban"])
        curves: dict[str, list[dict[str, Any]]] = {}
        for arm, fraction in (("replay", 0.5), ("no-replay", 1.0)):
            source = ReplayMixSource(rt.buffer, suburb_ids, new_fraction=fraction, seed=2, augment=augment)
            run_dir = root / arm
            curves[arm] = [{"step": 0, **anchor}]
            for step in range(plan.curve_every, plan.phase2_steps + 1, plan.curve_every):
                result = train_world_model(
                    source, _config(plan, step, seed=2, lr=settings.worldmodel.lr), run_dir,
                    resume=step > plan.curve_every,
                    init_from=phase1.checkpoint,
                )  # fmt: skip
                assert result.checkpoint is not None
                curves[arm].append({"step": step, **_score(result.checkpoint, held, plan)})
                print(f"  {arm:9s} step {step:5d}: {curves[arm][-1]}", flush=True)
        rt.close()

    key = "grid/mean_all"
    base = anchor[key]
    print("\nforgetting: first-world (grid) road IoU, mean of N, all regions, on held-out drives")
    print(f"{'step':>6} " + " ".join(f"{arm:>12}" for arm in curves))
    for i, point in enumerate(curves["replay"]):
        cells = " ".join(f"{(curves[arm][i][key] or float('nan')):12.2f}" for arm in curves)
        print(f"{point['step']:>6} {cells}")
    for arm in curves:
        final = curves[arm][-1]
        kept = (final[key] or 0.0) / base if base else float("nan")
        print(
            f"{arm:9s}: grid IoU {final[key]}  (retention {kept:.3f} of the phase-1 anchor {base}); "
            f"suburban IoU {final['suburban/mean_all']}"
        )
    print(json.dumps({"plan": plan.__dict__, "anchor": anchor, "curves": curves}, default=str))
    print(f"total {time.perf_counter() - started:.0f} s")
