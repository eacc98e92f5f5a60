"""Hyper-parameters of the stage-1 models (structure, texture) and of their training, as JSON-able dataclasses.

A checkpoint stores these next to its weights, so a loaded model rebuilds exactly the network it was trained as.
Defaults follow the paper's reference (PAPER_NOTES.md section 3), with widths small enough for a 2-core CPU.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Literal

from worldmodel.errors import CheckpointError

# Thresholds of the structure target: road above is confident road, below is confident not-road, between masked.
ROAD_CONFIDENT = 0.75
NOT_ROAD_CONFIDENT = 0.25


@dataclass(frozen=True)
class StructureConfig:
    """The stochastic latent-variable road predictor: encoder to 2x2, 128-d code, 32-d z, 10 prior modes."""

    grid_size: int = 64
    in_channels: int = 3  # road, intensity, observed (MODEL_INPUT_CHANNELS)
    base_width: int = 16  # channels after the stem; doubled per stride-2 level up to max_width
    max_width: int = 128
    code_dim: int = 128  # the dense code h of the shared encoder
    z_dim: int = 32
    n_modes: int = 10
    prior_hidden: int = 128
    kl_weight: float = 1e-4
    loss: Literal["bce", "l2"] = "bce"  # the reference code's default; the paper's text says L2
    # U-Net-style skips from the past encoder into the decoder. Off by default: the method decodes from
    # [h_past, z] alone; on, the decoder keeps the observed layout sharper at the cost of the code's role.
    skips: bool = False
    leaky_slope: float = 0.2

    def __post_init__(self) -> None:
        if self.grid_size < 4 or self.grid_size & (self.grid_size - 1):
            raise ValueError(f"structure grid size must be a power of two >= 4, got {self.grid_size}")
        for name in ("in_channels", "base_width", "max_width", "code_dim", "z_dim", "n_modes", "prior_hidden"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive")
        if self.loss not in ("bce", "l2"):
            raise ValueError(f"unknown structure loss {self.loss!r}")

    @property
    def levels(self) -> int:
        """Stride-2 levels from grid_size down to 2x2."""
        return int(math.log2(self.grid_size)) - 1

    def width(self, level: int) -> int:
        return min(self.base_width * 2**level, self.max_width)


@dataclass(frozen=True)
class TextureConfig:
    """The U-Net inpainting generator and the element-wise U-Net discriminator."""

    grid_size: int = 64
    gen_width: int = 16
    gen_depth: int = 4  # stride-2 levels of the generator U-Net
    disc_width: int = 16
    disc_depth: int = 3
    max_width: int = 128
    adv_weight: float = 1.0  # weight of the adversarial term against the masked MSE on observed road
    # Context-encoder holes: observed road hidden from the generator input and reconstructed under MSE.
    # 0 keeps the paper's recipe (MSE on observed road, adversarial on never-observed road only).
    hole_weight: float = 0.0
    leaky_slope: float = 0.2
    # Per-cell N(0, 1) noise planes fed to the generator. Without them the generator is a deterministic function
    # of its input and can only paint the conditional mean into a hole (flat grey, no markings); with them the
    # adversarial term can pull it towards samples. Inference draws the noise from a seed hashed from the sample,
    # so a stage-1 version still writes the same x_star for the same x_full. 0 is the paper's generator.
    noise_channels: int = 0

    def __post_init__(self) -> None:
        if self.noise_channels < 0:
            raise ValueError("noise_channels must be >= 0")
        if self.grid_size < 4 or self.grid_size & (self.grid_size - 1):
            raise ValueError(f"texture grid size must be a power of two >= 4, got {self.grid_size}")
        if self.grid_size >> self.gen_depth < 1 or self.grid_size >> self.disc_depth < 1:
            raise ValueError("U-Net depth too large for the grid size")
        for name in ("gen_width", "gen_depth", "disc_width", "disc_depth", "max_width"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisers and schedule of stage 1 (Adam 2e-4 / wd 1e-5 for structure; two Adams 1e-4, (0.5, 0.999))."""

    structure_steps: int = 400
    texture_steps: int = 300
    structure_batch: int = 32
    texture_batch: int = 16
    structure_lr: float = 2e-4
    structure_weight_decay: float = 1e-5
    texture_lr: float = 1e-4
    texture_betas: tuple[float, float] = (0.5, 0.999)
    augment: bool = True  # random 90-degree rotations and flips, identical on every channel
    seed: int = 0
    # Structure models trained from different seeds in a fresh run; the best on the holdout is kept.
    structure_restarts: int = 1
    # Exponential moving average of the generator's weights, which then serves (0: off, the paper's recipe).
    # The adversarial game oscillates; the average sits nearer its centre.
    texture_ema: float = 0.0
    # Every this many texture steps the serving generator is scored on holdout states (inpainted against observed
    # road intensity: mean, std, bright tail) and the best snapshot serves (see pseudo_gt.selection); 0: the last.
    texture_select_every: int = 0

    def __post_init__(self) -> None:
        for name in ("structure_batch", "texture_batch", "structure_restarts"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive")
        if self.structure_steps < 0 or self.texture_steps < 0:
            raise ValueError("steps must be >= 0")
        if self.texture_select_every < 0:
            raise ValueError("texture_select_every must be >= 0")
        if not 0.0 <= self.texture_ema < 1.0:
            raise ValueError("texture_ema must lie in [0, 1)")


@dataclass(frozen=True)
class Stage1Config:
    """Everything a stage-1 checkpoint needs to rebuild its networks."""

    structure: StructureConfig = field(default_factory=StructureConfig)
    texture: TextureConfig = field(default_factory=TextureConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    @classmethod
    def for_grid(cls, grid_size: int, skips: bool = False, **train: Any) -> Stage1Config:
        """Defaults for a grid size: one more encoder level at 128, one more U-Net level at 128 and 256."""
        extra = max(0, int(math.log2(grid_size)) - 6)
        return cls(
            structure=StructureConfig(grid_size=grid_size, skips=skips),
            texture=TextureConfig(grid_size=grid_size, gen_depth=4 + extra, disc_depth=3 + extra),
            train=TrainConfig(**train),
        )

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Stage1Config:
        try:
            structure = _build(StructureConfig, data.get("structure", {}))
            texture = _build(TextureConfig, data.get("texture", {}))
            train_data = dict(data.get("train", {}))
            if "texture_betas" in train_data:
                train_data["texture_betas"] = tuple(train_data["texture_betas"])
            train = _build(TrainConfig, train_data)
        except (TypeError, ValueError) as exc:
            raise CheckpointError(f"invalid stage-1 config: {exc}") from exc
        if structure.grid_size != texture.grid_size:
            raise CheckpointError("stage-1 config: structure and texture grid sizes differ")
        return cls(structure=structure, texture=texture, train=train)


def _build(kind: type[Any], data: dict[str, Any]) -> Any:
    known = {f.name for f in fields(kind)}
    unknown = set(data) - known
    if unknown:
        raise ValueError(f"unknown {kind.__name__} fields {sorted(unknown)}")
    return kind(**data)
