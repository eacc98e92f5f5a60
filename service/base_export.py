"""Write a pretraining run's models as the shipped base-model folder (``pwm pretrain --out RUN --export DIR``).

The world model ships its EMA weights in fp16 (half the bytes) when they score as the fp32 ones do: both are scored
on the run's held-out drives here, and both figures go into the manifest. The road labeller and stage 1 ship as
their checkpoints are (their weights are small). The folder is written beside its destination and renamed into
place, so a failed export leaves the previous base models as they were.
"""

from __future__ import annotations

import shlex
import shutil
import tempfile
from pathlib import Path
from typing import Any

from service.base_models import (
    MANIFEST,
    MODEL_CARD,
    PSEUDO_GT,
    ROAD_LABELLER,
    SHIPPED_FILES,
    WORLD_MODEL,
    BaseManifest,
    BaseModelEntry,
    ShippedFile,
    materialise,
    now_iso,
)
from service.errors import NotFoundError
from service.ingestion import file_sha256
from service.pretrain import (
    RECORD,
    WORLD_MODEL_RUN,
    PretrainPlan,
    PretrainRecord,
    git_commit,
    held_out_set,
    pretrain_settings,
    score_checkpoint,
)
from service.settings import Settings

# A fp16 copy "loses nothing" when no held-out drive's unobserved mean-of-N drops by more than this (IoU points).
FP16_TOLERANCE = 0.2


def _files(stage: Path, kind: str) -> list[ShippedFile]:
    return [
        ShippedFile(path=f"{kind}/{name}", sha256=file_sha256(path), bytes=path.stat().st_size)
        for name in SHIPPED_FILES[kind]
        if (path := stage / kind / name)
    ]


def _write_world_model(checkpoint: Path, dest: Path, half: bool) -> None:
    import torch

    from worldmodel.checkpoint import read_checkpoint
    from worldmodel.checkpoint_folder import read_tensors, write_json, write_tensors

    loaded = read_checkpoint(checkpoint)
    dest.mkdir(parents=True)
    shutil.copyfile(loaded.path / "config.json", dest / "config.json")
    ema = read_tensors(loaded.path / "ema.safetensors")
    dtype = torch.float16 if half else torch.float32
    write_tensors(dest / "ema.safetensors", {k: v.to(dtype) for k, v in ema.items()}, metadata={"format": "pwm-base/1"})
    losses = [float(x) for x in loaded.state.get("losses", [])][-500:]
    write_json(dest / "state.json", {"step": loaded.step, "trained_version": loaded.version, "losses": losses})


def _promoted_folder(settings: Settings, kind: str) -> tuple[str, Path] | None:
    """The run's promoted version of ``kind``; None when it has none (a labeller its gate rejected ships not)."""
    from service.runtime import open_runtime

    with open_runtime(settings) as rt:
        current = rt.registry.current(kind)
    return (current.version, Path(current.path)) if current is not None else None


def _copy_kind(src: Path, dest: Path, kind: str) -> None:
    dest.mkdir(parents=True)
    for name in SHIPPED_FILES[kind]:
        shutil.copyfile(src / name, dest / name)


def _drops(fp32: dict[str, Any], fp16: dict[str, Any]) -> dict[str, float]:
    out: dict[str, float] = {}
    for name, scores in fp32["held_out"].items():
        a, b = scores.get("unobserved_mean"), fp16["held_out"].get(name, {}).get("unobserved_mean")
        if a is not None and b is not None:
            out[name] = round(a - b, 2)
    return out


def export_base_models(base: Settings, run_dir: Path, dest: Path) -> BaseManifest:
    """Write ``dest`` (replaced as a whole) from the pretraining run in ``run_dir``."""
    import torch

    from worldmodel.checkpoint import latest_checkpoint

    record_path = run_dir / RECORD
    if not record_path.is_file():
        raise NotFoundError(f"{run_dir} holds no pretraining run ({RECORD} is missing)")
    record = PretrainRecord.model_validate_json(record_path.read_bytes())
    plan = PretrainPlan.model_validate(record.plan)
    settings = pretrain_settings(base, run_dir, plan)
    checkpoint = latest_checkpoint(run_dir / WORLD_MODEL_RUN)
    if checkpoint is None or record.world_model is None:
        raise NotFoundError(f"the pretraining run in {run_dir} has no world-model checkpoint yet")
    dest.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{dest.name}-", dir=dest.parent))
    stage.chmod(0o755)  # mkdtemp makes it private; package data must be readable by every user
    try:
        with tempfile.TemporaryDirectory(prefix="pwm-export-") as tmp:
            scratch = settings.model_copy(update={"data_dir": Path(tmp)})
            _write_world_model(checkpoint, stage / WORLD_MODEL, half=True)
            probe = BaseModelEntry(kind=WORLD_MODEL, version="", preset=plan.preset, files=[])
            half_dir = materialise(stage, probe.model_copy(update={"version": "fp16"}), scratch)
            with held_out_set(plan, settings, checkpoint) as held:
                fp32 = score_checkpoint(checkpoint, held, plan.eval_samples)
                fp16 = score_checkpoint(half_dir, held, plan.eval_samples)
            drops = _drops(fp32, fp16)
            if any(d > FP16_TOLERANCE for d in drops.values()):  # fp16 measurably worse: ship fp32
                shutil.rmtree(stage / WORLD_MODEL)
                _write_world_model(checkpoint, stage / WORLD_MODEL, half=False)
                half_dir = materialise(stage, probe.model_copy(update={"version": "fp32"}), scratch)
            from worldmodel.checkpoint import read_checkpoint

            wm_version = read_checkpoint(half_dir).version
        models = [
            BaseModelEntry(
                kind=WORLD_MODEL,
                version=wm_version,
                preset=plan.preset,
                files=_files(stage, WORLD_MODEL),
                metrics={
                    "steps": record.world_model["step"],
                    "trained_version": record.world_model["version"],
                    "held_out": fp16["held_out"] if not any(d > FP16_TOLERANCE for d in drops.values()) else fp32,
                    "held_out_fp32": fp32["held_out"],
                    "fp16_drop": drops,
                    "eval_samples": plan.eval_samples,
                },
            )
        ]
        for kind in (ROAD_LABELLER, PSEUDO_GT):
            promoted = _promoted_folder(settings, kind)
            if promoted is None:
                continue
            version, folder = promoted
            _copy_kind(folder, stage / kind, kind)
            summary = record.labeller if kind == ROAD_LABELLER else record.stage1
            metrics = {"held_out": summary.get("held_out")} if kind == ROAD_LABELLER and summary else {}
            preset = "roadnet" if kind == ROAD_LABELLER else "stage1"
            models.append(
                BaseModelEntry(kind=kind, version=version, preset=preset, files=_files(stage, kind), metrics=metrics)
            )
        manifest = BaseManifest(
            created_at=now_iso(),
            command=training_command(plan, int(record.world_model["step"])),
            git_commit=git_commit(Path(__file__).parent),
            torch_version=torch.__version__,
            plan=record.plan,
            wall_s=record.wall_s,
            models=models,
        )
        (stage / MANIFEST).write_text(manifest.model_dump_json(indent=1) + "\n")
        (stage / MODEL_CARD).write_text(model_card(manifest, record))
        old = dest.with_name(f".{dest.name}-old")
        if dest.exists():
            if old.exists():
                shutil.rmtree(old)
            dest.rename(old)
        stage.rename(dest)
        if old.exists():
            shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    return manifest


def training_command(plan: PretrainPlan, steps: int) -> str:
    """The command that trains these weights again: the run's plan, up to the step the export took. The schedule's
    warm-up is capped, so a run of ``steps`` and a longer run stopped there train the same weights."""
    args = [
        "pwm", "pretrain", "--out", "RUN", "--drives", str(plan.drives), "--duration", f"{plan.duration_s:g}",
        "--steps", str(steps), "--eval-every", str(plan.eval_every), "--preset", plan.preset,
        "--labeller-steps", str(plan.labeller_steps), "--stage1-steps", str(plan.stage1_steps),
    ]  # fmt: skip
    return " ".join(shlex.quote(a) for a in args)


def model_card(manifest: BaseManifest, record: PretrainRecord) -> str:
    """A short model card: what the models learned from, what they are not for, how to reproduce them."""
    plan = PretrainPlan.model_validate(record.plan)
    wm = manifest.entry(WORLD_MODEL)
    rl = manifest.entry(ROAD_LABELLER)
    lines = [
        "# pwm base models",
        "",
        f"Trained {manifest.created_at} by `{manifest.command}` (commit {manifest.git_commit or 'unknown'}, "
        f"torch {manifest.torch_version}).",
        "",
        "## What they learned from",
        f"- {plan.drives} simulated drives of {plan.duration_s:g} s (`sim/`, worlds {', '.join(plan.worlds)}, seeds "
        f"{plan.sim_seed}..{plan.sim_seed + plan.drives - 1}), with the simulator's per-point labels and odometry.",
        f"- World model: preset `{plan.preset}`, {wm.metrics.get('steps') if wm else '?'} steps, the service's "
        f"recipe (`worldmodel.recipe.DEFAULT_RECIPE`), trained on stage 1's x_star; seed {plan.train_seed}.",
        f"- Road labeller: RoadNet, {plan.labeller_steps} steps on the labelled drives; stage 1: "
        f"{plan.stage1_steps} structure and texture steps.",
        "",
        "## Held-out scores (simulated drives whose seeds pretraining never used)",
        "",
        "| drive | unobserved mean-of-N road IoU | best-of-N | observed agreement % | nearest observed cell |",
        "|---|---|---|---|---|",
    ]
    for name, s in (wm.metrics.get("held_out", {}) if wm else {}).items():
        lines.append(
            f"| {name} | {s.get('unobserved_mean')} | {s.get('unobserved_best')} | "
            f"{_fmt(s.get('observed_agreement'))} | {s.get('nearest_observed_cell')} |"
        )
    if rl and rl.metrics.get("held_out"):
        learned = rl.metrics["held_out"].get("learned", {})
        geometric = rl.metrics["held_out"].get("geometric", {})
        lines += [
            "",
            f"Road labeller on its held-out simulated drives: IoU {_fmt(learned.get('iou'))} against the true road "
            f"(the geometric classifier: {_fmt(geometric.get('iou'))}).",
        ]
    lines += [
        "",
        "## What they are not for",
        "- They have seen simulated worlds only. Real roads differ in texture, clutter and sensor; on a real",
        "  installation they are a starting point that the service fine-tunes on the user's drives, not a product",
        "  model. Never use them for safety decisions: samples are plausible worlds, not measurements.",
        "- 64 cells over 48 m around the ego car, 10 m of past and 25 m of future path; other geometries need",
        "  another pretraining.",
        "",
        "## Reproduce",
        f"`{manifest.command}` then `pwm pretrain --out RUN --export worldmodel/base`. The run resumes from its",
        "own checkpoints (`pretrain.json`), so it may span sittings; the same seed and thread count give the same",
        "weights.",
        "",
    ]
    return "\n".join(lines)


def _fmt(value: Any) -> str:
    return "n/a" if value is None else f"{float(value):.1f}"
