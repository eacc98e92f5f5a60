"""Architecture presets of the world model (the tables of ``presets.toml``) and the validated :class:`ModelConfig`
they are made of.

``bev256-paper`` is the paper-era configuration (widths 64 up to 32², 256 at 16² and 8², 512 at 4² and 1²;
about 32 M parameters) for GPUs; ``bev128`` the same family at 128²; ``bev64-cpu`` is sized to train usefully on
a small CPU-only machine in half an hour; ``tiny`` builds and trains quickly, for tests.

Learning rate: the paper's 1.5e-4 suits long GPU runs. For ``bev64-cpu`` on a CPU budget use about 2e-3: a
small lr does not get the model past predicting no road within a few hundred steps (docs/measurements.md).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from worldmodel.errors import UnknownPresetError
from worldmodel.layer_strings import (
    DecoderLayer,
    EncoderLayer,
    encoder_resolutions,
    parse_decoder,
    parse_encoder,
    parse_widths,
)

Likelihood = Literal["bernoulli-logistic", "dmol"]


class ModelConfig(BaseModel):
    """Everything needed to rebuild the network; stored as ``config.json`` next to the weights."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str
    grid_size: int = Field(gt=0, description="cells per side of the BEV state the model reads and writes")
    stem: int = Field(
        1,
        ge=1,
        description="space-to-depth factor: the input is folded into stem x stem blocks (pixel unshuffle) and the "
        "output unfolded back, so the network runs at grid_size / stem with stem² times the channels",
    )
    encoder: str = Field(description="encoder layer string, e.g. '64x2,64d2,32x2,...,4d4,1x2'")
    decoder: str = Field(description="decoder layer string, e.g. '1x1,4m1,4x2,8m4,...'")
    widths: str = Field(description="resolution:width for every resolution, e.g. '64:32,32:64,...'")
    zdim: int = Field(16, gt=0)
    bottleneck: float = Field(0.25, gt=0, le=1)
    likelihood: Likelihood = "bernoulli-logistic"
    n_mixtures: int = Field(10, gt=0, description="logistic mixture components (likelihood 'dmol')")
    no_bias_above: int = Field(64, gt=0, description="learned decoder start state only up to this resolution")
    max_samples: int = Field(64, gt=0, description="most samples one sample() call may ask for")
    sample_chunk: int = Field(32, gt=0, description="samples decoded per forward pass")
    grad_clip: float = Field(200.0, gt=0, description="recommended gradient clip for training")
    skip_threshold: float = Field(400.0, gt=0, description="recommended skip-update gradient norm")

    @model_validator(mode="after")
    def _consistent(self) -> ModelConfig:
        enc = parse_encoder(self.encoder)
        dec = parse_decoder(self.decoder)
        widths = parse_widths(self.widths)
        if self.grid_size % self.stem:
            raise ValueError(f"grid {self.grid_size} is not a multiple of the stem {self.stem}")
        top = self.network_grid
        if enc[0].resolution != top:
            raise ValueError(f"encoder starts at {enc[0].resolution}, the network's grid is {top}")
        if dec[-1].resolution != top:
            raise ValueError(f"decoder ends at {dec[-1].resolution}, the network's grid is {top}")
        produced = encoder_resolutions(enc)
        missing = sorted({layer.resolution for layer in dec} - produced)
        if missing:
            raise ValueError(f"decoder resolutions {missing} have no encoder activation")
        unwidthed = sorted((produced | {layer.resolution for layer in dec}) - set(widths))
        if unwidthed:
            raise ValueError(f"widths string lacks resolutions {unwidthed}")
        for res in produced:
            if int(widths[res] * self.bottleneck) < 1:
                raise ValueError(f"width {widths[res]} at {res} leaves no bottleneck channel")
        return self

    @property
    def network_grid(self) -> int:
        """Cells per side the network's finest layers run at (after the space-to-depth stem)."""
        return self.grid_size // self.stem

    @property
    def encoder_layers(self) -> list[EncoderLayer]:
        return parse_encoder(self.encoder)

    @property
    def decoder_layers(self) -> list[DecoderLayer]:
        return parse_decoder(self.decoder)

    @property
    def width_map(self) -> dict[int, int]:
        return parse_widths(self.widths)


def _load_presets() -> dict[str, ModelConfig]:
    """The presets of ``presets.toml`` (shipped beside this module), each validated, in the file's order."""
    tables = tomllib.loads((Path(__file__).resolve().parent / "presets.toml").read_text(encoding="utf-8"))
    return {name: ModelConfig(name=name, **fields) for name, fields in tables.items()}


PRESETS: dict[str, ModelConfig] = _load_presets()


def get_preset(name: str) -> ModelConfig:
    """The preset called ``name``; :class:`UnknownPresetError` lists the known ones otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise UnknownPresetError(f"unknown preset {name!r}; known: {', '.join(sorted(PRESETS))}") from None
