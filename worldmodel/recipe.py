"""The world model's training recipe: preset, BEV geometry, batch, learning-rate schedule, augmentation in metres,
likelihood and steps, with the defaults in one place.

Every trainer builds its :class:`~worldmodel.train.TrainConfig` through :meth:`TrainRecipe.train_config`: ``pwm
train``, each continual round, ``pwm run``'s first round (the service turns its settings into a recipe with
``service.training.get_train_recipe``) and ``benchmarks/bench_quality.py`` (which starts from
:data:`DEFAULT_RECIPE` and prints every override). ``docs/recipe.md`` explains the defaults.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from perception.augment import AugmentParams, augment
from perception.geometry import DEFAULT_GEOMETRY, PAPER_GEOMETRY, SampleGeometry
from perception.grid import N_CHANNELS
from worldmodel.errors import GeometryMismatchError
from worldmodel.presets import Likelihood, ModelConfig, get_preset

if TYPE_CHECKING:
    from worldmodel.train import TrainConfig


@dataclass(frozen=True)
class LrSchedule:
    """AdamW's learning rate: linear warm-up over a share of the run (capped), then constant at ``peak``."""

    # 2e-3 measured best for the 64-cell CPU presets on CPU budgets (docs/measurements.md); the paper's 1.5e-4
    # suits long GPU runs and barely moved the loss in 60 CPU steps.
    peak: float = 2e-3
    warmup_fraction: float = 0.1
    max_warmup_steps: int = 100

    def __post_init__(self) -> None:
        if not self.peak > 0 or not 0 <= self.warmup_fraction <= 1 or self.max_warmup_steps < 0:
            raise ValueError("lr peak must be positive, warmup_fraction in [0, 1], max_warmup_steps >= 0")

    def warmup_steps(self, steps: int) -> int:
        if self.warmup_fraction == 0 or self.max_warmup_steps == 0:
            return 0
        return min(self.max_warmup_steps, max(1, int(steps * self.warmup_fraction)))


@dataclass(frozen=True)
class StatePairAugment:
    """One random transform per training pair, identical on past and target (replay sources stack them along the
    channel axis), with the recipe's ranges in metres turned into cells of its geometry."""

    params: AugmentParams
    geometry: SampleGeometry

    def __call__(self, stack: NDArray[np.float32], rng: np.random.Generator) -> NDArray[np.float32]:
        if stack.shape[-1] != self.geometry.grid_size or stack.shape[-2] != self.geometry.grid_size:
            raise GeometryMismatchError(
                f"training states are {stack.shape[-2]}x{stack.shape[-1]} cells; the recipe's geometry is "
                f"{self.geometry.describe()}"
            )
        channels = stack.shape[0]
        if stack.ndim == 3 and channels % N_CHANNELS == 0:
            # As separate states: each one's cells shifted in from outside the grid must read "unseen".
            states = stack.reshape(channels // N_CHANNELS, N_CHANNELS, *stack.shape[1:])
            return augment(states, rng, self.params, cell_m=self.geometry.cell_m).reshape(stack.shape)
        return augment(stack, rng, self.params, cell_m=self.geometry.cell_m)


@dataclass(frozen=True)
class TrainRecipe:
    """How a world model is trained. ``augment`` None trains without augmentation; ``likelihood`` None keeps the
    preset's; ``steps`` is a standalone run's length (continual rounds pass their own)."""

    # bev64-s2d, the shipped base model's preset: a fine-tune must keep its parent's architecture, and from scratch
    # it reached more held-out IoU per CPU-minute than bev64-cpu (docs/base-model.md).
    preset: str = "bev64-s2d"
    geometry: SampleGeometry = DEFAULT_GEOMETRY
    batch_size: int = 8
    lr: LrSchedule = field(default_factory=LrSchedule)
    augment: AugmentParams | None = field(default_factory=AugmentParams)
    likelihood: Likelihood | None = None
    steps: int = 300

    def __post_init__(self) -> None:
        if self.batch_size < 1 or self.steps < 0:
            raise ValueError("batch_size must be positive and steps non-negative")
        check_grid(self.architecture(), self.geometry.grid_size, "the recipe's geometry")

    def architecture(self) -> ModelConfig:
        arch = get_preset(self.preset)
        if self.likelihood is not None and self.likelihood != arch.likelihood:
            arch = ModelConfig(**{**arch.model_dump(), "likelihood": self.likelihood})
        return arch

    def with_overrides(self, **changes: Any) -> TrainRecipe:
        """A copy with ``changes`` (recipe fields; None values ignored), validated again."""
        return replace(self, **{k: v for k, v in changes.items() if v is not None})

    def augmenter(self) -> StatePairAugment | None:
        return None if self.augment is None else StatePairAugment(self.augment, self.geometry)

    def train_config(
        self,
        *,
        steps: int | None = None,
        seed: int = 0,
        device: str = "auto",
        num_threads: int | None = None,
        checkpoint_every: int | None = None,
        log_every: int = 10,
    ) -> TrainConfig:
        """The one place a :class:`TrainConfig` is assembled from a recipe."""
        from worldmodel.train import TrainConfig  # lazy: torch only when training

        total = self.steps if steps is None else steps
        arch = self.architecture()
        return TrainConfig(
            preset=self.preset,
            model=arch if arch != get_preset(self.preset) else None,
            steps=total,
            batch_size=self.batch_size,
            lr=self.lr.peak,
            warmup_steps=self.lr.warmup_steps(total),
            seed=seed,
            device=device,
            num_threads=num_threads,
            checkpoint_every=max(100, total // 10) if checkpoint_every is None else checkpoint_every,
            log_every=log_every,
            geometry=self.geometry,
        )

    def describe(self) -> str:
        aug = self.augment
        if aug is None:
            augmentation = "none"
        else:
            extras = ", 90° turns" * aug.rot90 + ", intensity" * aug.intensity
            augmentation = (
                f"rotation ±{aug.max_rotation_deg:g}°, shift ±{aug.max_translation_m:g} m, "
                f"zoom ±{aug.max_zoom:g}, warp {aug.warp_strength_m:g} m{extras}"
            )
        return (
            f"preset {self.preset} ({self.architecture().likelihood}), {self.geometry.describe()}, batch "
            f"{self.batch_size}, lr {self.lr.peak:g} (warm-up {self.lr.warmup_fraction:g} of the run, at most "
            f"{self.lr.max_warmup_steps}), {self.steps} steps, augmentation: {augmentation}"
        )


def check_grid(arch: ModelConfig, grid_size: int, what: str) -> None:
    """Refuse states of another grid size than the architecture's input."""
    if arch.grid_size != grid_size:
        raise GeometryMismatchError(
            f"{what} has {grid_size} cells per side, but preset {arch.name} expects {arch.grid_size}: ingest with "
            f"perception.grid_size = {arch.grid_size} or pick a {grid_size}-cell preset"
        )


def check_geometries(expected: SampleGeometry, found: Sequence[tuple[str, SampleGeometry]]) -> None:
    """Refuse training on states ingested with another geometry than ``expected`` (``found``: (name, geometry))."""
    wrong = [(name, g) for name, g in found if g != expected]
    if wrong:
        listed = "; ".join(f"{name}: {g.describe()}" for name, g in wrong[:3])
        more = f" (and {len(wrong) - 3} more)" if len(wrong) > 3 else ""
        raise GeometryMismatchError(
            f"{len(wrong)} log(s) in the buffer were ingested with another geometry than the recipe's "
            f"({expected.describe()}): {listed}{more}. Re-ingest them or set the perception settings to match."
        )


DEFAULT_RECIPE = TrainRecipe()
# The paper's 256-cell geometry and learning rate, for a GPU (bev256-paper).
PAPER_RECIPE = TrainRecipe(
    preset="bev256-paper", geometry=PAPER_GEOMETRY, lr=LrSchedule(peak=1.5e-4, max_warmup_steps=100), steps=100_000
)
RECIPES: dict[str, TrainRecipe] = {"default": DEFAULT_RECIPE, "paper": PAPER_RECIPE}


def trained_geometry(train_config: dict[str, Any]) -> SampleGeometry | None:
    """The geometry a checkpoint was trained on (``LoadedCheckpoint.train``); None for checkpoints from before
    the geometry was recorded."""
    raw = train_config.get("geometry")
    return SampleGeometry(**raw) if isinstance(raw, dict) else None
