"""Stage-1 training: the structure model first (WTA prior), then the texture GAN on the frozen structure.

Data come from any ``Stage1Source`` (the service adapts the replay buffer); training never touches a database.
Per structure step both half-states of a sample are inputs predicting its full state: ``x_past`` and the part
the future added (see ``targets.future_half_state``). A step whose loss is not finite is skipped, not applied.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from worldmodel.device import resolve_device
from worldmodel.ema import ema_rate, make_ema, update_ema
from worldmodel.errors import CheckpointError, WorldModelError
from worldmodel.pseudo_gt.checkpoint import Stage1Checkpoint, latest_checkpoint, load_checkpoint, save_checkpoint
from worldmodel.pseudo_gt.compose import completed_structure
from worldmodel.pseudo_gt.config import Stage1Config
from worldmodel.pseudo_gt.facade import PseudoGroundTruth
from worldmodel.pseudo_gt.selection import Snapshot, SnapshotSelector
from worldmodel.pseudo_gt.structure import StructureModel
from worldmodel.pseudo_gt.targets import check_states, future_half_state, random_dihedral
from worldmodel.pseudo_gt.texture import (
    CellDiscriminator,
    TextureGenerator,
    TextureInputs,
    discriminator_loss,
    generator_loss,
    sample_noise,
)
from worldmodel.pseudo_gt_defaults import MODE_SCORE_STATES

log = logging.getLogger(__name__)

ProgressFn = Callable[[str, int, int, dict[str, float]], None]  # (phase, step, total, losses)
RESTART_SEED_STRIDE = 1  # seed offset between structure candidates
SELECTION_STATES = 64  # holdout states the texture snapshots are scored on


@dataclass
class Stage1Batch:
    """Training pairs in probability space, ``(B, 6, H, W)`` float32 each."""

    x_past: NDArray[np.float32]
    x_full: NDArray[np.float32]


class Stage1Source(Protocol):
    """Anything that hands out training pairs (the replay buffer, through the service; a list in tests)."""

    def next_batch(self, batch_size: int) -> Stage1Batch: ...


@dataclass
class Stage1Result:
    """What one training run produced."""

    version: str
    path: Path
    parent: str | None
    structure_steps: int
    texture_steps: int
    skipped_steps: int
    structure_loss: float | None  # mean reconstruction loss over the last 10 % of the run's steps
    texture_mse: float | None
    seconds: float
    mode: int = 0  # the prior mode inference decodes
    mode_scores: list[float] = field(default_factory=list)  # holdout loss per mode, when scored
    losses: dict[str, list[float]] = field(default_factory=dict)


def _holdout_states(source: Stage1Source, states: int, batch: int) -> NDArray[np.float32]:
    """A fixed set of about ``states`` x_full states drawn from ``source``."""
    drawn = [source.next_batch(batch).x_full for _ in range(max(1, -(-states // batch)))]
    return np.ascontiguousarray(np.concatenate(drawn), dtype=np.float32)


def _tail_mean(values: list[float]) -> float | None:
    if not values:
        return None
    tail = values[-max(1, len(values) // 10) :]
    return float(np.mean(tail))


class Stage1Trainer:
    """Owns the three networks and their optimisers; checkpoints and resumes them."""

    def __init__(self, config: Stage1Config, device: str = "cpu") -> None:
        self.config = config
        self.device = resolve_device(device)
        train = config.train
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(train.seed)
            self.structure = StructureModel(config.structure).to(self.device)
            self.generator = TextureGenerator(config.texture).to(self.device)
            self.discriminator = CellDiscriminator(config.texture).to(self.device)
        self.opt_structure = torch.optim.Adam(
            self.structure.parameters(), lr=train.structure_lr, weight_decay=train.structure_weight_decay
        )
        self.opt_generator = torch.optim.Adam(
            self.generator.parameters(), lr=train.texture_lr, betas=train.texture_betas
        )
        self.opt_discriminator = torch.optim.Adam(
            self.discriminator.parameters(), lr=train.texture_lr, betas=train.texture_betas
        )
        # With texture_ema the average serves; it starts as a copy, so a run without texture steps is unchanged.
        self.generator_ema = make_ema(self.generator) if train.texture_ema > 0 else None
        self.rng = torch.Generator().manual_seed(train.seed)
        self.steps = {"structure": 0, "texture": 0}
        self.skipped = 0
        self.parent: str | None = None

    # -- checkpoints -------------------------------------------------------------------------------------
    def checkpoint(self, extra_state: dict[str, Any] | None = None) -> Stage1Checkpoint:
        return Stage1Checkpoint(
            config=self.config,
            structure=self.structure.state_dict(),
            texture=self.serving_generator.state_dict(),
            generator_raw=self.generator.state_dict() if self.generator_ema is not None else {},
            discriminator=self.discriminator.state_dict(),
            optimizers={
                "structure": self.opt_structure.state_dict(),
                "generator": self.opt_generator.state_dict(),
                "discriminator": self.opt_discriminator.state_dict(),
            },
            state={"steps": dict(self.steps), "parent": self.parent, "skipped": self.skipped, **(extra_state or {})},
        )

    @property
    def serving_generator(self) -> TextureGenerator:
        """The generator that fills x_star: the weight average when ``texture_ema`` is on."""
        ema = self.generator_ema
        return ema if isinstance(ema, TextureGenerator) else self.generator

    def _load_generators(self, ckpt: Stage1Checkpoint) -> None:
        # texture.safetensors holds what serves; the raw weights behind an average travel separately. A
        # checkpoint from a run without an average (or before averaging existed) starts both from its weights.
        self.generator.load_state_dict(ckpt.generator_raw or ckpt.texture)
        if self.generator_ema is not None:
            self.generator_ema.load_state_dict(ckpt.texture)

    def _load_weights(self, ckpt: Stage1Checkpoint, action: str) -> None:
        """The networks' weights from ``ckpt``, refused when its architecture differs from this run's; ``action``
        ("resume", "initialise") says in the error what could not be done."""
        if ckpt.config.structure != self.config.structure or ckpt.config.texture != self.config.texture:
            raise CheckpointError(f"cannot {action}: the checkpoint's architecture differs from the requested one")
        try:
            self.structure.load_state_dict(ckpt.structure)
            self._load_generators(ckpt)
            if ckpt.discriminator:
                self.discriminator.load_state_dict(ckpt.discriminator)
        except (RuntimeError, KeyError, ValueError) as exc:
            raise CheckpointError(f"cannot {action} from checkpoint: {exc}") from exc

    def restore(self, ckpt: Stage1Checkpoint) -> None:
        """Continue from a checkpoint read with ``training_state=True``; its version becomes the parent."""
        self._load_weights(ckpt, "resume")
        try:
            for name, opt in (
                ("structure", self.opt_structure),
                ("generator", self.opt_generator),
                ("discriminator", self.opt_discriminator),
            ):
                if name in ckpt.optimizers:
                    opt.load_state_dict(ckpt.optimizers[name])
        except (RuntimeError, KeyError, ValueError) as exc:
            raise CheckpointError(f"cannot resume from checkpoint: {exc}") from exc
        steps = ckpt.state.get("steps", {})
        self.steps = {"structure": int(steps.get("structure", 0)), "texture": int(steps.get("texture", 0))}
        self.parent = ckpt.state.get("version")
        # A resumed run must not replay the first run's augmentation and noise sequence.
        self.rng.manual_seed(self.config.train.seed + 1_000_003 * (self.steps["structure"] + self.steps["texture"]))

    def initialise_from(self, ckpt: Stage1Checkpoint) -> None:
        """Start a new run from another checkpoint's weights (fine-tuning): fresh optimisers and step counts.

        Unlike :meth:`restore`, the optimiser moments are not carried over: the data and the schedule of the
        new run differ, and stale Adam moments would steer its first steps. The source becomes the parent.
        """
        self._load_weights(ckpt, "initialise")
        self.parent = ckpt.state.get("version")

    def pseudo_ground_truth(self) -> PseudoGroundTruth:
        """The current weights as a serving facade (copies, so training can go on)."""
        ckpt = self.checkpoint()
        return PseudoGroundTruth.from_checkpoint(ckpt, device=str(self.device))

    # -- steps -------------------------------------------------------------------------------------------
    def _checked(self, batch: Stage1Batch) -> tuple[Tensor, Tensor]:
        """The batch's (x_past, x_full) as float32 tensors on the device, refused if malformed."""
        size = self.config.structure.grid_size
        x_past = torch.as_tensor(np.ascontiguousarray(batch.x_past, dtype=np.float32), device=self.device)
        x_full = torch.as_tensor(np.ascontiguousarray(batch.x_full, dtype=np.float32), device=self.device)
        check_states(x_past, size, "x_past")
        check_states(x_full, size, "x_full")
        return x_past, x_full

    def _tensors(self, batch: Stage1Batch) -> tuple[Tensor, Tensor]:
        """:meth:`_checked`, then the training augmentation."""
        x_past, x_full = self._checked(batch)
        if self.config.train.augment:
            x_past, x_full = random_dihedral([x_past, x_full], self.rng)
        return x_past, x_full

    def structure_step(self, batch: Stage1Batch) -> dict[str, float]:
        self.structure.train()
        x_past, x_full = self._tensors(batch)
        x_in = torch.cat([x_past, future_half_state(x_past, x_full)])
        losses = self.structure.losses(x_in, x_full, generator=self.rng)
        if not torch.isfinite(losses.total):
            self.skipped += 1
            log.warning("structure step %d skipped: loss %s", self.steps["structure"], float(losses.total))
            return {"total": float("nan")}
        self.opt_structure.zero_grad(set_to_none=True)
        losses.total.backward()
        self.opt_structure.step()
        self.steps["structure"] += 1
        return {
            "total": losses.total.item(),
            "reconstruction": losses.reconstruction.item(),
            "kl": losses.kl.item(),
        }

    def score_modes(self, source: Stage1Source, states: int = MODE_SCORE_STATES) -> list[float]:
        """Mean loss of every prior mode on about ``states`` pairs from ``source`` (``StructureModel.mode_losses``:
        predicting road the future saw from the past alone). Empty when no pair had such cells."""
        self.structure.eval()
        sums = torch.zeros(self.config.structure.n_modes, device=self.device)
        cells = torch.zeros((), device=self.device)
        batch = self.config.train.structure_batch
        for _ in range(max(1, -(-states // batch))):
            s, n = self.structure.mode_losses(*self._checked(source.next_batch(batch)))
            sums += s
            cells += n
        if float(cells) == 0:
            log.warning("mode scoring found no cell the future saw and the past did not")
            return []
        return [float(v) for v in sums / cells]

    def _holes(self, t: TextureInputs) -> tuple[TextureInputs, Tensor]:
        """Hide random rectangles of observed road from the generator (context-encoder training)."""
        b, h, w = t.road.shape
        mask = torch.zeros((b, h, w), device=t.road.device)
        for i in range(b):
            hh = int(torch.randint(h // 8, h // 3 + 1, (1,), generator=self.rng))
            ww = int(torch.randint(w // 8, w // 3 + 1, (1,), generator=self.rng))
            r = int(torch.randint(0, h - hh + 1, (1,), generator=self.rng))
            c = int(torch.randint(0, w - ww + 1, (1,), generator=self.rng))
            mask[i, r : r + hh, c : c + ww] = 1.0
        hidden = t.m_real * mask
        keep = 1.0 - hidden
        return replace(t, intensity=t.intensity * keep, m_real=t.m_real * keep, m_fake=t.m_fake + hidden), hidden

    def texture_step(self, batch: Stage1Batch) -> dict[str, float]:
        cfg = self.config.texture
        self.structure.eval()
        self.generator.train()
        self.discriminator.train()
        _, x_full = self._tensors(batch)
        with torch.no_grad():
            prob = self.structure.predict(x_full)
        full = completed_structure(x_full, prob)
        inputs, hidden = self._holes(full) if cfg.hole_weight > 0 else (full, None)
        inputs = sample_noise(inputs, cfg.noise_channels, self.rng)

        generated = self.generator(inputs)
        composed = TextureGenerator.compose(inputs, generated)
        d_loss = discriminator_loss(self.discriminator, inputs, composed)
        self.opt_discriminator.zero_grad(set_to_none=True)
        if torch.isfinite(d_loss):
            d_loss.backward()
            self.opt_discriminator.step()

        g = generator_loss(
            self.discriminator, inputs, generated, cfg.adv_weight, full.intensity, hidden, cfg.hole_weight
        )
        if not (torch.isfinite(g.total) and torch.isfinite(d_loss)):
            self.skipped += 1
            log.warning("texture step %d skipped: non-finite loss", self.steps["texture"])
            return {"generator": float("nan")}
        self.opt_generator.zero_grad(set_to_none=True)
        g.total.backward()
        self.opt_generator.step()
        if self.generator_ema is not None:
            update_ema(
                self.generator_ema, self.generator, ema_rate(self.config.train.texture_ema, self.steps["texture"])
            )
            # Batch-norm statistics are not averaged: the average uses the trained generator's running ones.
            for mine, theirs in zip(self.generator_ema.buffers(), self.generator.buffers(), strict=True):
                mine.copy_(theirs)
        self.steps["texture"] += 1
        return {
            "generator": g.total.item(),
            "mse": g.mse.item(),
            "adversarial": g.adversarial.item(),
            "hole": g.hole.item(),
            "discriminator": d_loss.item(),
        }


def train_stage1(
    source: Stage1Source,
    config: Stage1Config,
    out_root: Path,
    resume: bool = False,
    init_from: Path | None = None,
    structure_steps: int | None = None,
    texture_steps: int | None = None,
    device: str = "cpu",
    on_progress: ProgressFn | None = None,
    holdout: Stage1Source | None = None,
    score_states: int = MODE_SCORE_STATES,
) -> Stage1Result:
    """Train structure then texture and write a checkpoint under ``out_root/<version>`` (marked LATEST).

    With ``resume`` the newest checkpoint under ``out_root`` (if any) is continued, optimiser state included.
    Otherwise ``init_from`` (a checkpoint folder) seeds the weights of a fresh run. Either way the new version
    records the checkpoint it started from as its parent. Step counts default to the config's.
    After the structure steps every prior mode is scored on about ``score_states`` ``holdout`` pairs (``source``
    when None); with ``config.train.structure_restarts`` > 1 a fresh run trains that many structure candidates
    and keeps the one whose inference mode scores best, before the texture model trains on its predictions.
    """
    start = time.perf_counter()
    trainer = Stage1Trainer(config, device=device)
    previous = latest_checkpoint(out_root) if resume else None
    if previous is not None:
        trainer.restore(load_checkpoint(previous, training_state=True))
        log.info("resuming stage 1 from %s", previous.name)
    elif init_from is not None:
        trainer.initialise_from(load_checkpoint(Path(init_from), training_state=True, optimizers=False))
        log.info("stage 1 initialised from %s", Path(init_from).name)
    n_structure = config.train.structure_steps if structure_steps is None else structure_steps
    n_texture = config.train.texture_steps if texture_steps is None else texture_steps
    if n_structure < 0 or n_texture < 0:
        raise WorldModelError("step counts must be >= 0")
    history: dict[str, list[float]] = {"structure": [], "texture_mse": [], "adversarial": [], "discriminator": []}

    fresh = previous is None and init_from is None
    candidates = config.train.structure_restarts if fresh and n_structure > 0 else 1
    trainer, mode_scores, candidate_scores, history["structure"] = _best_structure(
        trainer, source, holdout or source, n_structure, candidates, on_progress, score_states
    )
    chosen, snapshot_scores = _train_texture(trainer, source, holdout or source, n_texture, history, on_progress)

    seconds = time.perf_counter() - start
    structure_loss, texture_mse = _tail_mean(history["structure"]), _tail_mean(history["texture_mse"])
    summary: dict[str, Any] = {
        "structure_loss": structure_loss,
        "texture_mse": texture_mse,
        "seconds": seconds,
        "mode": trainer.structure.default_mode(),
        "mode_scores": mode_scores,
        "structure_seed": trainer.config.train.seed,
        "structure_candidate_scores": candidate_scores,
        "texture_snapshot": None if chosen is None else {"step": chosen.step, "distance": chosen.distance},
        "texture_snapshot_scores": snapshot_scores,
    }
    version, path = save_checkpoint(out_root, trainer.checkpoint(summary))
    log.info("stage 1 trained in %.1f s: version %s", seconds, version)
    return Stage1Result(
        version=version,
        path=path,
        parent=trainer.parent,
        structure_steps=n_structure,
        texture_steps=n_texture,
        skipped_steps=trainer.skipped,
        structure_loss=structure_loss,
        texture_mse=texture_mse,
        seconds=seconds,
        losses=history,
        mode=int(summary["mode"]),
        mode_scores=mode_scores,
    )


def _best_structure(
    first: Stage1Trainer,
    source: Stage1Source,
    holdout: Stage1Source,
    steps: int,
    candidates: int,
    on_progress: ProgressFn | None,
    score_states: int = MODE_SCORE_STATES,
) -> tuple[Stage1Trainer, list[float], list[float], list[float]]:
    """Train ``candidates`` structure models (``first``, then fresh trainers seeded seed + 1, ...) and keep the one
    whose inference mode scores lowest on ``holdout``.

    Returns (kept trainer, its per-mode scores, every candidate's score, its loss curve). Measured on the pseudo-GT
    benchmark's data, about half of 7 single runs of the same recipe were weak (x_star IoU 0.09-0.14 against
    0.29-0.48 on cells x_full never saw) and this score told them apart (>= 0.16 against <= 0.11).
    """
    config = first.config
    best: tuple[float, Stage1Trainer, list[float], list[float]] | None = None
    candidate_scores: list[float] = []
    for i in range(candidates):
        seed = config.train.seed + RESTART_SEED_STRIDE * i
        trainer = (
            first
            if i == 0
            else Stage1Trainer(replace(config, train=replace(config.train, seed=seed)), str(first.device))
        )
        curve: list[float] = []
        for step in range(steps):
            losses = trainer.structure_step(source.next_batch(config.train.structure_batch))
            if "reconstruction" in losses:
                curve.append(losses["reconstruction"])
            if on_progress is not None:
                on_progress("structure", i * steps + step + 1, candidates * steps, losses)
        scores = trainer.score_modes(holdout, score_states) if steps > 0 else []
        score = scores[trainer.structure.default_mode()] if scores else float("inf")
        if scores:
            candidate_scores.append(score)
        if candidates > 1:
            log.info("structure candidate %d (seed %d): holdout loss %.4f", i, seed, score)
        if best is None or score < best[0]:
            best = (score, trainer, scores, curve)
    if best is None:  # candidates >= 1 always; this keeps the type checker and a future caller honest
        raise WorldModelError("no structure candidate was trained")
    return best[1], best[2], candidate_scores, best[3]


def _train_texture(
    trainer: Stage1Trainer,
    source: Stage1Source,
    holdout: Stage1Source,
    steps: int,
    history: dict[str, list[float]],
    on_progress: ProgressFn | None,
) -> tuple[Snapshot | None, list[tuple[int, float]]]:
    """The texture GAN's steps; with ``texture_select_every`` the best-scored snapshot serves at the end."""
    train = trainer.config.train
    every = train.texture_select_every
    selector = None
    if every > 0 and steps > 0:
        selector = SnapshotSelector(_holdout_states(holdout, SELECTION_STATES, train.texture_batch))
    for step in range(steps):
        losses = trainer.texture_step(source.next_batch(train.texture_batch))
        if "mse" in losses:
            history["texture_mse"].append(losses["mse"])
            history["adversarial"].append(losses["adversarial"])
            history["discriminator"].append(losses["discriminator"])
        if selector is not None and ((step + 1) % every == 0 or step + 1 == steps):
            selector.consider(step + 1, trainer.pseudo_ground_truth().fill(selector.x_full), trainer.serving_generator)
        if on_progress is not None:
            on_progress("texture", step + 1, steps, losses)
    if selector is None:
        return None, []
    return selector.restore_best(trainer.serving_generator), selector.history
