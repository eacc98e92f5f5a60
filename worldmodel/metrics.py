"""Road IoU of sampled worlds, mean and best of N, in the paper's Table 3 layout.

Protocol (paper §V, PAPER_NOTES §5): a cell is road when its road probability exceeds 0.5. The target is the
future-integrated observation x_full, scored only where it was observed: "all regions" = cells observed in
x_full, "unobserved only" = cells observed in x_full but not in x_past. On simulated logs the true complete
world is a second target: "all" = every cell, "unobserved" = every cell not observed in x_past.

IoU is computed per state and per sample; "mean of N" averages a state's first N samples, "best of N" takes
their maximum; both are then averaged over states (in percent). A state whose region holds no road in either
the target or the prediction has no defined IoU there and is left out of that average.

Two deterministic baselines complete ``x_past`` without learning anything, so a model's table can be read
against them on the same states: "past only" (unseen cells are not road) and "nearest observed cell" (each
unseen cell copies the road value of the observed cell nearest to it).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from perception.grid import Channel

THRESHOLD = 0.5
SAMPLE_COUNTS = (1, 2, 4, 8, 16, 32)  # the paper's Table 3 columns


def sample_counts_up_to(n: int) -> tuple[int, ...]:
    """The Table 3 columns a run drawing ``n`` samples per state can fill: the powers of two up to ``n``."""
    if n < 1:
        raise ValueError(f"a table needs at least one sample per state, got {n}")
    return tuple(2**k for k in range(n.bit_length()))


_ROW_LABELS = {
    "mean_all": "Mean (all regions)",
    "best_all": "Best (all regions)",
    "mean_unobserved": "Mean (unob. only)",
    "best_unobserved": "Best (unob. only)",
    "truth_mean_all": "Mean (all, vs truth)",
    "truth_best_all": "Best (all, vs truth)",
    "truth_mean_unobserved": "Mean (unob., vs truth)",
    "truth_best_unobserved": "Best (unob., vs truth)",
}


def road_iou(pred_road: NDArray[np.floating], target_road: NDArray[np.bool_], region: NDArray[np.bool_]) -> Any:
    """IoU of ``pred_road > 0.5`` (…, H, W) against ``target_road`` (H, W) within ``region`` (H, W).

    Returns one value per leading index (a float for a single map); NaN where the union is empty.
    """
    pred = np.asarray(pred_road) > THRESHOLD
    target = np.asarray(target_road, dtype=bool) & region
    pred = pred & region
    inter = np.logical_and(pred, target).sum(axis=(-2, -1))
    union = np.logical_or(pred, target).sum(axis=(-2, -1))
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, inter / np.maximum(union, 1), np.nan)
    return iou if iou.ndim else float(iou)


@dataclass
class EvalTable:
    """The Table 3 numbers: ``rows[key][i]`` is the IoU in percent for ``ns[i]`` samples (None: not enough)."""

    ns: tuple[int, ...]
    rows: dict[str, list[float | None]]
    n_states: int
    counted: dict[str, int] = field(default_factory=dict)

    def value(self, row: str, n: int) -> float | None:
        return self.rows[row][self.ns.index(n)]

    def as_dict(self) -> dict[str, Any]:
        return {
            "ns": list(self.ns),
            "n_states": self.n_states,
            "states_counted": dict(self.counted),
            "rows": {key: list(values) for key, values in self.rows.items()},
        }

    def as_text(self, title: str = "road IoU (%)") -> str:
        label_w = max(len(_ROW_LABELS[k]) for k in self.rows) + 2
        header = f"{'#samples':<{label_w}}" + "".join(f"{n:>8d}" for n in self.ns)
        lines = [f"{title}  ({self.n_states} states)", header]
        for key, values in self.rows.items():
            cells = "".join(f"{v:>8.2f}" if v is not None else f"{'-':>8}" for v in values)
            lines.append(f"{_ROW_LABELS[key]:<{label_w}}" + cells)
        return "\n".join(lines)


class Table3Accumulator:
    """Adds states one at a time (so N samples of a whole validation split never sit in memory together)."""

    def __init__(self, ns: Sequence[int] = SAMPLE_COUNTS) -> None:
        self.ns = tuple(sorted({int(n) for n in ns}))
        if not self.ns or self.ns[0] < 1:
            raise ValueError("sample counts must be positive")
        self._values: dict[str, list[list[float]]] = {}
        self.n_states = 0
        self.max_available = 0

    def _add_region(self, key: str, ious: NDArray[np.floating]) -> None:
        rows = self._values.setdefault(key, [[] for _ in self.ns])
        for i, n in enumerate(self.ns):
            if n > len(ious):
                continue
            head = ious[:n]
            if np.all(np.isnan(head)):
                continue
            rows[i].append(
                float(np.nanmean(head)) if key.startswith(("mean", "truth_mean")) else float(np.nanmax(head))
            )

    def add(
        self,
        samples: NDArray[np.floating],
        x_past: NDArray[np.floating],
        x_full: NDArray[np.floating],
        truth: NDArray[np.floating] | None = None,
        deterministic: bool = False,
    ) -> None:
        """One state: ``samples`` (N, 2, H, W) or (N, H, W) road; states (C, H, W) in probability space.

        ``deterministic`` marks a single prediction that stands for every N (a baseline).
        """
        road = samples[:, 0] if samples.ndim == 4 else samples
        seen_past = x_past[Channel.OBSERVED] > 0.5
        seen_full = x_full[Channel.OBSERVED] > 0.5
        target = x_full[Channel.ROAD] > THRESHOLD
        ious_all = road_iou(road, target, seen_full)
        ious_unobs = road_iou(road, target, seen_full & ~seen_past)
        if deterministic:
            count = max(self.ns)
            ious_all = np.repeat(ious_all[:1], count)
            ious_unobs = np.repeat(ious_unobs[:1], count)
        for stat in ("mean", "best"):
            self._add_region(f"{stat}_all", ious_all)
            self._add_region(f"{stat}_unobserved", ious_unobs)
        if truth is not None:
            true_road = truth[Channel.ROAD] > THRESHOLD
            everywhere = np.ones_like(seen_past)
            t_all = road_iou(road, true_road, everywhere)
            t_unobs = road_iou(road, true_road, ~seen_past)
            if deterministic:
                t_all = np.repeat(t_all[:1], max(self.ns))
                t_unobs = np.repeat(t_unobs[:1], max(self.ns))
            for stat in ("mean", "best"):
                self._add_region(f"truth_{stat}_all", t_all)
                self._add_region(f"truth_{stat}_unobserved", t_unobs)
        self.n_states += 1
        self.max_available = max(self.max_available, len(ious_all))

    def table(self) -> EvalTable:
        order = [k for k in _ROW_LABELS if k in self._values]
        rows: dict[str, list[float | None]] = {}
        counted: dict[str, int] = {}
        for key in order:
            rows[key] = [100.0 * float(np.mean(v)) if v else None for v in self._values[key]]
            counted[key] = max((len(v) for v in self._values[key]), default=0)
        if not rows:
            rows = {k: [None] * len(self.ns) for k in list(_ROW_LABELS)[:4]}
        return EvalTable(ns=self.ns, rows=rows, n_states=self.n_states, counted=counted)


def past_only_road(x_past: NDArray[np.floating]) -> NDArray[np.float32]:
    """The "past only" baseline: ``x_past``'s road where it was observed, not road (0) everywhere else. (H, W)."""
    seen = np.asarray(x_past[Channel.OBSERVED]) > 0.5
    return np.where(seen, x_past[Channel.ROAD], 0.0).astype(np.float32)


def nearest_observed_road(x_past: NDArray[np.floating]) -> NDArray[np.float32]:
    """The "nearest observed cell" baseline: every cell takes the road value of the observed cell nearest to it
    (Euclidean distance in cells; observed cells keep their own). With nothing observed, nothing is road. (H, W).
    """
    seen = np.asarray(x_past[Channel.OBSERVED]) > 0.5
    road = np.asarray(x_past[Channel.ROAD], dtype=np.float32)
    if not seen.any():
        return np.zeros_like(road)
    # The transform measures the distance to the nearest zero of its input: zeros at the observed cells.
    _, (rows, cols) = ndimage.distance_transform_edt(~seen, return_indices=True)
    return road[rows, cols]


Baseline = Callable[[NDArray[np.floating]], NDArray[np.float32]]

# Name -> (what it does, in a few words; the completion of one x_past). Scored with ``deterministic=True``.
BASELINES: dict[str, tuple[str, Baseline]] = {
    "past_only": ("past only (unseen = not road)", past_only_road),
    "nearest_observed": ("nearest observed cell", nearest_observed_road),
}


def evaluate_samples(
    samples: Sequence[NDArray[np.floating]],
    x_past: Sequence[NDArray[np.floating]],
    x_full: Sequence[NDArray[np.floating]],
    truths: Sequence[NDArray[np.floating] | None] | None = None,
    ns: Sequence[int] = SAMPLE_COUNTS,
) -> EvalTable:
    """Table 3 for a set of states: ``samples[i]`` (N, 2, H, W) were drawn for ``x_past[i]``."""
    acc = Table3Accumulator(ns)
    truth_list = list(truths) if truths is not None else [None] * len(samples)
    for s, past, full, truth in zip(samples, x_past, x_full, truth_list, strict=True):
        acc.add(np.asarray(s), np.asarray(past), np.asarray(full), None if truth is None else np.asarray(truth))
    return acc.table()


def observed_agreement(samples: NDArray[np.floating], x_past: NDArray[np.floating]) -> float | None:
    """Share of the cells observed in ``x_past`` where a sample's road (> 0.5) is the given road (> 0.5), averaged
    over the samples: whether a model reproduces what it was shown. ``samples`` (N, 2, H, W) or (N, H, W) road.

    A fraction in [0, 1]; None when ``x_past`` observed no cell (nothing to agree with).
    """
    road = np.asarray(samples)
    road = road[:, 0] if road.ndim == 4 else road
    seen = np.asarray(x_past[Channel.OBSERVED]) > 0.5
    if not seen.any():
        return None
    given = np.asarray(x_past[Channel.ROAD]) > THRESHOLD
    agree = (road > THRESHOLD) == given  # (N, H, W)
    return float(agree[:, seen].mean())
