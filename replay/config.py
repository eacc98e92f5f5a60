"""``BufferConfig``: what a replay buffer is told beside where it lives (capacity, eviction, the validation split,
prioritized replay); the service builds it from ``Settings.replay``."""

from __future__ import annotations

from dataclasses import dataclass

from replay.errors import CapacityError, InvalidFieldError
from replay.eviction import EVICTIONS


@dataclass(frozen=True)
class BufferConfig:
    """Capacity counts samples (``capacity_samples``) and/or blob bytes on disk (``capacity_bytes``); None: no
    bound. ``fifo`` evicts the oldest insertions; ``reservoir`` keeps a uniform sample of everything ever offered
    (Algorithm R, its random choices derived from ``seed`` and the offer count so they are reproducible across
    restarts). ``val_fraction`` of the logs (by content hash and ``seed``) are held out for validation. The
    priority fields are prioritized replay's exponents and floor (``replay.priorities``, ``replay.sampling``)."""

    capacity_samples: int | None = None
    capacity_bytes: int | None = None
    eviction: str = "fifo"
    val_fraction: float = 0.2
    seed: int = 0
    priority_alpha: float = 0.6
    priority_beta: float = 0.4
    priority_eps: float = 1e-3
    recency_half_life: float = 0.25

    def __post_init__(self) -> None:
        if self.capacity_samples is not None and self.capacity_samples < 1:
            raise CapacityError(f"capacity_samples must be at least 1, got {self.capacity_samples}")
        if self.capacity_bytes is not None and self.capacity_bytes < 1:
            raise CapacityError(f"capacity_bytes must be at least 1, got {self.capacity_bytes}")
        if self.eviction not in EVICTIONS:
            raise CapacityError(f"eviction must be one of {EVICTIONS}, got {self.eviction!r}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise InvalidFieldError(f"val_fraction must lie in [0, 1), got {self.val_fraction}")
