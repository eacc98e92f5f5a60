"""The draws of the random world families (``sim.randomise``): one generator per parameter group, with the few
draw shapes the module docstring's tables use."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TypeVar

import numpy as np

STREAM_BASE = 20  # k of the first parameter stream (see sim.randomise's docstring)

K = TypeVar("K")
T = TypeVar("T")


class Draw:
    """A random generator with the few draw shapes the tables above use, values rounded to 4 decimals."""

    def __init__(self, seed: int, stream: int) -> None:
        self.rng = np.random.default_rng([seed, STREAM_BASE + stream])

    def u(self, lo: float, hi: float) -> float:
        return round(float(self.rng.uniform(lo, hi)), 4)

    def span(self, low: tuple[float, float], extra: tuple[float, float]) -> tuple[float, float]:
        """A (low, high) range: low from ``low``, high that plus a draw from ``extra``."""
        a = self.u(*low)
        return a, round(a + self.u(*extra), 4)

    def chance(self, p: float) -> bool:
        return bool(self.rng.random() < p)

    def maybe(self, p: float, lo: float, hi: float) -> float:
        """U(lo, hi) with probability ``p``, else 0 (both draws always made, so streams stay aligned)."""
        hit = self.chance(p)
        value = self.u(lo, hi)
        return value if hit else 0.0

    def pick(self, table: Mapping[K, float]) -> K:
        keys = list(table)
        weights = np.array([table[k] for k in keys], dtype=np.float64)
        return keys[int(self.rng.choice(len(keys), p=weights / weights.sum()))]

    def integer(self, lo: int, hi: int) -> int:
        """Uniform on lo..hi inclusive."""
        return int(self.rng.integers(lo, hi + 1))


def by_setting(setting: str, urban: T, suburban: T, rural: T) -> T:
    return {"urban": urban, "suburban": suburban, "rural": rural}[setting]
