"""Architecture presets of the world model and the validated :class:`ModelConfig` they are made of.

``bev256-paper`` is the paper-era configuration (widths 64 up to 32², 256 at 16² and 8², 512 at 4² and 1²;
about 32 M parameters) for GPUs; ``bev128`` the same family at 128²; ``bev64-cpu`` is sized to train usefully on
a small CPU-only machine in half an hour; ``tiny`` builds and trains quickly, for tests.

Learning rate: the paper's 1.5e-4 suits long GPU runs. For ``bev64-cpu`` on a CPU budget use about 2e-3: a
small lr does not get the model past predicting no road within a few hundred steps (docs/measurements.md).
"""

from __future__ import annotations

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


PRESETS: dict[str, ModelConfig] = {
    # The authors' bev256 family with the paper-era custom widths (PAPER_NOTES §4); meant for a GPU.
    "bev256-paper": ModelConfig(
        name="bev256-paper",
        grid_size=256,
        encoder="256x3,256d2,128x8,128d2,64x12,64d2,32x17,32d2,16x7,16d2,8x5,8d2,4x5,4d4,1x4",
        decoder="1x2,4m1,4x3,8m4,8x4,16m8,16x9,32m16,32x21,64m32,64x13,128m64,128x7,256m128",
        widths="256:64,128:64,64:64,32:64,16:256,8:256,4:512,1:512",
        zdim=16,
        no_bias_above=256,  # the authors' bev256 setting; the 128² and 256² start states are 5 M of the 32 M
        max_samples=64,
        sample_chunk=8,
        grad_clip=130.0,
        skip_threshold=180.0,
    ),
    # The authors' bev128 strings and widths.
    "bev128": ModelConfig(
        name="bev128",
        grid_size=128,
        encoder="128x5,128d2,64x11,64d2,32x20,32d2,16x9,16d2,8x8,8d2,4x7,4d4,1x5",
        decoder="1x2,4m1,4x3,8m4,8x7,16m8,16x15,32m16,32x31,64m32,64x12,128m64,128x6",
        widths="128:64,64:64,32:64,16:256,8:256,4:512,1:512",
        zdim=16,
        no_bias_above=128,
        max_samples=64,
        # Small chunks: the 128² maps of a bigger chunk fall out of the CPU's cache (docs/measurements.md).
        sample_chunk=4,
        grad_clip=175.0,
        skip_threshold=280.0,
    ),
    # Shallow and narrow (about 1.6 M parameters) so that half an hour on a CPU is a few thousand steps at
    # batch 8 (docs/measurements.md). The widest layers sit at the coarse resolutions, where they are cheap.
    "bev64-cpu": ModelConfig(
        name="bev64-cpu",
        grid_size=64,
        encoder="64x2,64d2,32x2,32d2,16x2,16d2,8x2,8d2,4x2,4d4,1x2",
        decoder="1x1,4m1,4x2,8m4,8x2,16m8,16x2,32m16,32x2,64m32,64x1",
        widths="64:32,32:64,16:96,8:128,4:128,1:128",
        zdim=16,
        no_bias_above=64,
        max_samples=64,
        sample_chunk=32,
        grad_clip=200.0,
        skip_threshold=400.0,
    ),
    # bev64-cpu's grid with a 2x2 space-to-depth stem: the network runs at 32² and below with 4x the channels
    # (bottleneck 0.5, so its 3x3 convolutions are 32-64 channels wide, not 8-24), which keeps a CPU's
    # convolution kernels busy: more work per step at about bev64-cpu's step rate (docs/measurements.md).
    # The shipped base model's preset.
    "bev64-s2d": ModelConfig(
        name="bev64-s2d",
        grid_size=64,
        stem=2,
        encoder="32x2,32d2,16x3,16d2,8x3,8d2,4x2,4d4,1x2",
        decoder="1x1,4m1,4x2,8m4,8x3,16m8,16x3,32m16,32x2",
        widths="32:64,16:128,8:128,4:128,1:128",
        zdim=16,
        bottleneck=0.5,
        no_bias_above=32,
        max_samples=64,
        sample_chunk=32,
        grad_clip=200.0,
        skip_threshold=400.0,
    ),
    # For tests: builds in milliseconds, a training step in tens of milliseconds.
    "tiny": ModelConfig(
        name="tiny",
        grid_size=64,
        encoder="64x1,64d4,16x1,16d4,4x1,4d4,1x1",
        decoder="1x1,4m1,4x1,16m4,16x1,64m16",
        widths="64:8,16:16,4:16,1:16",
        zdim=4,
        # A learned 64² start state lets this weak a model still memorise one sample (the overfit test).
        no_bias_above=64,
        max_samples=16,
        sample_chunk=8,
    ),
}


def get_preset(name: str) -> ModelConfig:
    """The preset called ``name``; :class:`UnknownPresetError` lists the known ones otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise UnknownPresetError(f"unknown preset {name!r}; known: {', '.join(sorted(PRESETS))}") from None
