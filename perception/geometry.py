"""What one world state covers: the BEV square (cells, metres) and the path lengths of its past and future windows.

The defaults here are the ones every consumer starts from: ``IngestConfig``, the service's perception settings and
the world model's training recipe (``worldmodel.recipe``), so a buffer ingested with the defaults is what the
default preset expects. ``docs/recipe.md`` has the measurements behind them.
"""

from __future__ import annotations

from dataclasses import dataclass

from perception.grid import SUPPORTED_SIZES, GridSpec


@dataclass(frozen=True)
class SampleGeometry:
    """A square of ``grid_size`` cells over ``extent_m`` metres; ``past_m`` of path behind the present frame
    make ``x_past``, another ``future_m`` ahead complete ``x_full``."""

    # Measured on simulated drives (docs/recipe.md): the 48 m square with a short past and a longer future gives
    # the CPU preset dense, learnable states; the paper's 80 m + 80 m needs 160 m of path per sample, so an
    # ordinary short drive made none.
    grid_size: int = 64
    extent_m: float = 48.0
    past_m: float = 10.0
    future_m: float = 25.0

    def __post_init__(self) -> None:
        if self.grid_size not in SUPPORTED_SIZES:
            raise ValueError(f"grid size must be one of {SUPPORTED_SIZES}, got {self.grid_size}")
        if not (self.extent_m > 0 and self.past_m > 0 and self.future_m > 0):
            raise ValueError("extent_m, past_m and future_m must be positive")

    @property
    def grid(self) -> GridSpec:
        return GridSpec(self.grid_size, self.extent_m)

    @property
    def cell_m(self) -> float:
        return self.extent_m / self.grid_size

    @property
    def min_path_m(self) -> float:
        """The path a log must cover to make one sample: a full past window, then a full future window."""
        return self.past_m + self.future_m

    def describe(self) -> str:
        return (
            f"{self.grid_size} cells over {self.extent_m:g} m ({self.cell_m:.3g} m/cell), "
            f"past {self.past_m:g} m, future {self.future_m:g} m"
        )


DEFAULT_GEOMETRY = SampleGeometry()
# The paper's: 256 cells over 80 m, 80 m of path behind and ahead of every sample (PAPER_NOTES §2).
PAPER_GEOMETRY = SampleGeometry(grid_size=256, extent_m=80.0, past_m=80.0, future_m=80.0)
