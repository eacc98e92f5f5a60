"""Pretraining of the base models pwm ships: simulate randomised drives, ingest them, train the road labeller,
stage 1 and the world model with the service's own recipe, and score the world model on held-out drives as it
trains.

Everything lives under one folder (``pwm pretrain --out DIR``): the drives, a SQLite replay buffer, the
checkpoints, and ``pretrain.json``, the run's record (its plan, what each stage produced, the learning curve and
wall times). A run resumes from that record: finished stages are skipped and the world model continues its own
last checkpoint (``worldmodel.train.train_world_model`` with ``resume``), so a run may span several sittings or
machines; ``--steps`` may be raised on a later sitting to train on. The learning-rate schedule is the plan's, not
the sitting's (``stop_at``), so a run trained in pieces equals an uninterrupted one.
"""

from __future__ import annotations

import json
import logging
import subprocess
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ConfigDict, Field

from durable.atomic import write_file_atomically
from service.errors import ServiceError
from service.settings import Settings

if TYPE_CHECKING:
    from replay.buffer import ReplayBuffer
    from service.evaluation import HeldOutStates

log = logging.getLogger(__name__)

RECORD = "pretrain.json"
WORLD_MODEL_RUN = "world-model-run"

# (stage, done, total): what a caller's progress bar shows.
Progress = Callable[[str, int, int], None]


class PretrainMismatchError(ServiceError, ValueError):
    """``--out`` holds a run of another plan: resuming it would mix two recipes."""


class HeldOutDrive(BaseModel):
    """A simulated drive no pretraining drive shares a seed with, scored after every training segment."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    world: str
    seed: int = Field(ge=0)


# One drive per named style and one of the family pretraining never draws (``sim.randomise``), on seeds far from
# the training drives'.
DEFAULT_HELD_OUT = (
    HeldOutDrive(world="grid", seed=900_001),
    HeldOutDrive(world="suburban", seed=900_002),
    HeldOutDrive(world="rural", seed=900_003),
    HeldOutDrive(world="random-holdout", seed=900_004),
)


class PretrainPlan(BaseModel):
    """What a pretraining run does. All of it but how far and how often it scores and checkpoints is fixed for a
    run's life."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    drives: int = Field(24, gt=1, description="simulated training drives (at least two: the labeller holds one out)")
    worlds: tuple[str, ...] = Field(("random",), description="world families, drawn in turn")
    duration_s: float = Field(30.0, gt=0, description="seconds per drive")
    world_size_m: float = Field(600.0, ge=200, le=2000, description="side of every simulated world, held-out ones too")
    sim_seed: int = Field(1000, ge=0, description="drive i is simulated with seed sim_seed + i")
    preset: str = "bev64-s2d"
    world_steps: int = Field(3000, gt=0, description="world-model optimiser steps of the whole run")
    eval_every: int = Field(250, gt=0, description="world-model steps between held-out scorings")
    checkpoint_every: int = Field(50, gt=0, description="world-model steps between resumable checkpoints")
    labeller_steps: int = Field(600, gt=0)
    stage1_steps: int = Field(200, gt=0, description="structure and texture steps of stage 1")
    train_seed: int = 0
    held_out: tuple[HeldOutDrive, ...] = DEFAULT_HELD_OUT
    held_out_duration_s: float = Field(30.0, gt=0)
    held_out_states: int = Field(24, gt=0, description="states scored per held-out drive")
    eval_samples: int = Field(8, gt=0, le=64, description="N sampled worlds per held-out state")

    def fixed(self) -> dict[str, Any]:
        """The fields a resumed run must share with the run it continues."""
        return self.model_dump(mode="json", exclude={"world_steps", "eval_every", "checkpoint_every"})


def pretrain_settings(base: Settings, out_dir: Path, plan: PretrainPlan) -> Settings:
    """The settings a run works under: its own SQLite buffer in ``out_dir/work``, the plan's preset, and poses from
    the simulator's odometry (pretraining drives are simulated; KISS-ICP would only cost time here)."""
    values = base.model_dump()
    values.pop("database_url", None)
    values["data_dir"] = out_dir / "work"
    values["worldmodel"] = {**values["worldmodel"], "preset": plan.preset, "seed": plan.train_seed}
    values["perception"] = {**values["perception"], "odometry": "log"}
    return Settings.model_validate(values)


class PretrainRecord(BaseModel):
    """``pretrain.json``: the plan, each stage's summary, the learning curve and the wall time spent per stage."""

    plan: dict[str, Any]
    drives: list[str] = Field(default_factory=list)
    labeller: dict[str, Any] | None = None
    stage1: dict[str, Any] | None = None
    world_model: dict[str, Any] | None = None
    curve: list[dict[str, Any]] = Field(default_factory=list)
    wall_s: dict[str, float] = Field(default_factory=dict)
    sittings: list[dict[str, Any]] = Field(default_factory=list)

    def add_wall(self, stage: str, seconds: float) -> None:
        self.wall_s[stage] = round(self.wall_s.get(stage, 0.0) + seconds, 1)


def saved_plan(out_dir: Path) -> dict[str, Any]:
    """The plan of the run recorded in ``out_dir`` ({} when there is none yet)."""
    path = out_dir / RECORD
    return dict(PretrainRecord.model_validate_json(path.read_bytes()).plan) if path.is_file() else {}


def load_record(out_dir: Path, plan: PretrainPlan) -> PretrainRecord:
    """The run's record, or a fresh one; a record of another plan raises :class:`PretrainMismatchError`."""
    path = out_dir / RECORD
    if not path.is_file():
        return PretrainRecord(plan=plan.model_dump(mode="json"))
    record = PretrainRecord.model_validate_json(path.read_bytes())
    saved = PretrainPlan.model_validate(record.plan).fixed()
    if saved != plan.fixed():
        differing = sorted(k for k in saved if saved[k] != plan.fixed().get(k))
        raise PretrainMismatchError(
            f"{out_dir} holds a pretraining run of another plan ({', '.join(differing)} differ)"
        )
    record.plan = plan.model_dump(mode="json")
    return record


def save_record(out_dir: Path, record: PretrainRecord) -> None:
    write_file_atomically(out_dir / RECORD, record.model_dump_json(indent=1))


def git_commit(cwd: Path) -> str | None:
    """The source tree's commit (None outside a git checkout): the manifest says which code trained a model."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def drive_path(work: Path, world: str, seed: int) -> Path:
    return work / "drives" / f"{world}-{seed}.mcap"


def simulate_drive(work: Path, world: str, seed: int, duration_s: float, size_m: float = 600.0) -> Path:
    """A labelled simulated drive (kept: the road labeller re-reads its logs); already there: kept as it is, since
    the simulator is deterministic in its seed."""
    from sim.log import SimConfig, simulate_log

    path = drive_path(work, world, seed)
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        config = SimConfig.build(seed=seed, world=world, duration_s=duration_s, size_m=size_m, labels=True)
        simulate_log(path, config)
    return path


def training_drives(plan: PretrainPlan) -> list[tuple[str, int]]:
    """(world, seed) of every pretraining drive: the families in turn, seeds counting up from ``sim_seed``."""
    return [(plan.worlds[i % len(plan.worlds)], plan.sim_seed + i) for i in range(plan.drives)]


def _stage_drives(
    plan: PretrainPlan, settings: Settings, buffer: ReplayBuffer, record: PretrainRecord, progress: Progress
) -> None:
    from service.ingestion import file_sha256, ingest_into_buffer

    work = settings.data_dir
    drives = training_drives(plan)
    for i, (world, seed) in enumerate(drives):
        name = drive_path(work, world, seed).name
        if name in record.drives:
            continue
        progress("simulate + ingest drives", i, len(drives))
        started = time.monotonic()
        path = simulate_drive(work, world, seed, plan.duration_s, plan.world_size_m)
        # Every fifth drive, from the second on, is validation: the labeller and stage 1 hold those out.
        split = "val" if i % 5 == 1 else "train"
        buffer.register_log(file_sha256(path), path.name, path.stat().st_size, path=str(path.resolve()), split=split)
        ingest_into_buffer(path, buffer, settings)
        record.drives.append(name)
        record.add_wall("drives", time.monotonic() - started)
    progress("simulate + ingest drives", len(drives), len(drives))


@contextmanager
def held_out_set(plan: PretrainPlan, settings: Settings, model_dir: Path) -> Iterator[dict[str, HeldOutStates]]:
    """Each held-out drive simulated and ingested once (temporary buffers) with the geometry of ``model_dir``."""
    from service.evaluation import held_out_states

    with ExitStack() as stack:
        held: dict[str, HeldOutStates] = {}
        for drive in plan.held_out:
            held_out_dir = settings.data_dir / "held-out"
            path = simulate_drive(held_out_dir, drive.world, drive.seed, plan.held_out_duration_s, plan.world_size_m)
            held[f"{drive.world}-{drive.seed}"] = stack.enter_context(
                held_out_states(settings, path, model_dir, 64, max_states=plan.held_out_states)
            )
        yield held


def score_checkpoint(model_dir: Path, held: dict[str, HeldOutStates], n: int) -> dict[str, Any]:
    """Held-out road IoU of a checkpoint on every held-out drive, beside the nearest-observed-cell baseline."""
    from service.evaluation import score_held_out
    from worldmodel.model import WorldModel

    model = WorldModel.load(model_dir, device="cpu")
    scores: dict[str, Any] = {}
    for name, states in held.items():
        result = score_held_out(model, states, n)
        table = result.table
        nearest = result.baselines["nearest_observed"]
        scores[name] = {
            "unobserved_mean": _value(table, "mean_unobserved", n),
            "unobserved_best": _value(table, "best_unobserved", n),
            "observed_agreement": result.observed_agreement,
            "nearest_observed_cell": _value(nearest, "mean_unobserved", n),
            "states": result.states,
        }
    return {"version": model.version, "held_out": scores}


def _value(table: dict[str, Any], row: str, n: int) -> float | None:
    """Row ``row`` at N = ``n`` of an ``EvalTable.as_dict()``."""
    ns = list(table.get("ns", []))
    values = table.get("rows", {}).get(row)
    if n not in ns or values is None or values[ns.index(n)] is None:
        return None
    return round(float(values[ns.index(n)]), 2)


def _stage_world_model(
    plan: PretrainPlan,
    settings: Settings,
    buffer: ReplayBuffer,
    record: PretrainRecord,
    out_dir: Path,
    progress: Progress,
) -> None:
    from service.ingestion import sample_geometry
    from service.training import build_train_config, check_buffer_geometry, replay_source
    from worldmodel.checkpoint import latest_checkpoint, read_checkpoint
    from worldmodel.train import train_world_model

    run_dir = out_dir / WORLD_MODEL_RUN
    config = build_train_config(
        settings,
        steps=plan.world_steps,
        seed=plan.train_seed,
        checkpoint_every=plan.checkpoint_every,
        preset=plan.preset,
    )
    # A run's warm-up is fixed by its first sitting's plan, so raising --steps later does not change the past.
    if record.world_model is not None and "warmup_steps" in record.world_model:
        config = config.model_copy(update={"warmup_steps": int(record.world_model["warmup_steps"])})
    check_buffer_geometry(buffer, sample_geometry(settings))
    latest = latest_checkpoint(run_dir)
    step = read_checkpoint(latest).step if latest is not None else 0
    scored = {int(p["step"]) for p in record.curve}
    with ExitStack() as stack:
        held: dict[str, HeldOutStates] | None = None
        while True:
            # Score the newest checkpoint first if it has no point yet (a sitting ended between training and scoring).
            if latest is not None and step not in scored and (step % plan.eval_every == 0 or step == plan.world_steps):
                started = time.monotonic()
                if held is None:
                    held = stack.enter_context(held_out_set(plan, settings, latest))
                point = {"step": step, **score_checkpoint(latest, held, plan.eval_samples)}
                record.curve.append(point)
                scored.add(step)
                record.add_wall("world_model_eval", time.monotonic() - started)
                log.info("pretraining: step %d held-out %s", step, json.dumps(point["held_out"]))
                save_record(out_dir, record)
            if step >= plan.world_steps:
                break
            target = min(plan.world_steps, (step // plan.eval_every + 1) * plan.eval_every)
            started = time.monotonic()

            def on_progress(p: Any) -> None:
                progress("world model", p.step, plan.world_steps)

            result = train_world_model(
                replay_source(settings, buffer), config, run_dir, resume=True, on_progress=on_progress, stop_at=target
            )
            record.add_wall("world_model", time.monotonic() - started)
            step, latest = result.step, result.checkpoint
            record.world_model = {
                "preset": plan.preset,
                "step": step,
                "warmup_steps": config.warmup_steps,
                "checkpoint": str(result.checkpoint),
                "version": result.version,
                "steps_per_s_last_sitting": round(result.steps_per_s, 3),
                "final_loss": result.final_loss,
            }
            save_record(out_dir, record)


def run_pretraining(
    base: Settings, plan: PretrainPlan, out_dir: Path, progress: Progress | None = None
) -> PretrainRecord:
    """Run (or resume) the pretraining in ``out_dir``; returns its record, saved after every stage and segment."""
    from service.pseudo_gt import regenerate, train_stage1
    from service.road_labeller import train_road_labeller
    from service.runtime import open_runtime
    from service.training import TrainRequest

    out_dir.mkdir(parents=True, exist_ok=True)
    record = load_record(out_dir, plan)
    report = progress or (lambda stage, done, total: None)
    settings = pretrain_settings(base, out_dir, plan)
    sitting = {"started": time.time(), "commit": git_commit(Path(__file__).parent)}
    record.sittings.append(sitting)
    with open_runtime(settings) as rt:
        _stage_drives(plan, settings, rt.buffer, record, report)
        save_record(out_dir, record)
        if record.labeller is None:
            report("road labeller", 0, 1)
            started = time.monotonic()
            record.labeller = train_road_labeller(rt, steps=plan.labeller_steps)
            record.add_wall("labeller", time.monotonic() - started)
            save_record(out_dir, record)
        if record.stage1 is None:
            report("stage 1", 0, 1)
            started = time.monotonic()
            trained = train_stage1(rt, TrainRequest(steps=plan.stage1_steps))  # each of its two models
            regenerated = regenerate(rt, mode="all")
            record.stage1 = {"trained": trained, "regenerated": _regeneration_summary(regenerated)}
            record.add_wall("stage1", time.monotonic() - started)
            save_record(out_dir, record)
        _stage_world_model(plan, settings, rt.buffer, record, out_dir, report)
    sitting["ended"] = time.time()
    save_record(out_dir, record)
    return record


def _regeneration_summary(report: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in report.items() if k != "skipped"} | {"skipped": len(report.get("skipped") or [])}
