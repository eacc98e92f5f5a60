"""The pieces of a continual-learning round that are policy, not plumbing: the replay mix, the fixed
validation set, and the promotion gate.

Replay is what keeps the model from forgetting older drives: each fine-tuning batch holds a share
(``new_fraction``) of the round's new samples and fills the rest from the whole training split with the configured
sampling strategy. With ``new_fraction = 1`` the round sees only new data (the "no replay" arm of the forgetting
benchmark).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from worldmodel.metrics import EvalTable, Table3Accumulator, sample_counts_up_to
from worldmodel.train import TrainBatch

log = logging.getLogger(__name__)

# The gate's metric: mean-of-N road IoU on cells unobserved in x_past (what the model exists to imagine), with
# all-region IoU as a second guard so a candidate cannot trade the seen world for the unseen one.
GATE_ROWS = ("mean_unobserved", "mean_all")


class _Buffer(Protocol):
    def sample(self, batch_size: int, strategy: str = ..., split: str = ..., rng: Any = ...) -> Any: ...

    def get(self, ids: Sequence[int]) -> Any: ...

    def update_priorities(self, ids: Sequence[int], losses: Sequence[float]) -> Any: ...


Augment = Callable[[NDArray[np.float32], np.random.Generator], NDArray[np.float32]]


class ReplayMixSource:
    """A :class:`worldmodel.train.BatchSource` mixing a round's new samples with replay from the whole buffer."""

    def __init__(
        self,
        buffer: _Buffer,
        new_ids: Sequence[int],
        new_fraction: float,
        strategy: str = "uniform",
        seed: int = 0,
        augment: Augment | None = None,
    ) -> None:
        if not 0.0 <= new_fraction <= 1.0:
            raise ValueError(f"new_fraction must be in [0, 1], got {new_fraction}")
        self.buffer = buffer
        self.new_ids = np.asarray(list(new_ids), dtype=np.int64)
        self.new_fraction = new_fraction
        self.strategy = strategy
        self.seed = seed
        self.augment = augment
        self.rng = np.random.default_rng(seed)
        self.drawn_new = 0
        self.drawn_replay = 0

    def prepare(self, rank: int, world_size: int, start_step: int) -> None:
        # A resumed run draws a fresh stream keyed by where it resumes, so it does not replay the same batches.
        self.rng = np.random.default_rng([self.seed, rank, world_size, start_step])

    def split_counts(self, batch_size: int) -> tuple[int, int]:
        """How many of a batch come from the new samples and how many from replay."""
        if self.new_ids.size == 0:
            return 0, batch_size
        n_new = int(round(batch_size * self.new_fraction))
        return n_new, batch_size - n_new

    def next_batch(self, batch_size: int) -> TrainBatch:
        n_new, n_old = self.split_counts(batch_size)
        ids: list[int] = []
        pasts: list[NDArray[np.float32]] = []
        targets: list[NDArray[np.float32]] = []
        if n_new:
            chosen = self.rng.choice(self.new_ids, size=n_new, replace=self.new_ids.size < n_new)
            got = self.buffer.get([int(i) for i in chosen])
            ids += [int(i) for i in got.ids]
            pasts.append(np.asarray(got.x_past, np.float32))
            targets.append(np.asarray(got.x_target, np.float32))
        if n_old:
            got = self.buffer.sample(n_old, strategy=self.strategy, split="train", rng=self.rng)
            ids += [int(i) for i in got.ids]
            pasts.append(np.asarray(got.x_past, np.float32))
            targets.append(np.asarray(got.x_target, np.float32))
        self.drawn_new += n_new
        self.drawn_replay += n_old
        x_past = np.concatenate(pasts)
        x_target = np.concatenate(targets)
        if self.augment is not None:
            x_past, x_target = self._augment_pairs(x_past, x_target)
        return TrainBatch(ids=ids, x_past=x_past, x_target=x_target)

    def _augment_pairs(
        self, x_past: NDArray[np.float32], x_target: NDArray[np.float32]
    ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        # One transform per sample, applied to past and target stacked together so they stay aligned.
        assert self.augment is not None
        c = x_past.shape[1]
        out_p = np.empty_like(x_past)
        out_t = np.empty_like(x_target)
        for i in range(x_past.shape[0]):
            both = self.augment(np.concatenate([x_past[i], x_target[i]]), self.rng)
            out_p[i], out_t[i] = both[:c], both[c:]
        return out_p, out_t

    def report_losses(self, ids: Sequence[int], losses: Sequence[float]) -> None:
        self.buffer.update_priorities(list(ids), list(losses))


def validation_ids(all_val_ids: Sequence[int], limit: int) -> list[int]:
    """A fixed, deterministic subset of the validation split: evenly spaced over the ids in order, so two
    evaluations of the same buffer score the same states, and the set only grows as validation logs arrive."""
    ordered = sorted(int(i) for i in all_val_ids)
    if len(ordered) <= limit:
        return ordered
    picks = np.linspace(0, len(ordered) - 1, limit).round().astype(int)
    return [ordered[i] for i in picks]


class _Sampler(Protocol):
    def sample(self, state: NDArray[np.float32], n: int, temperature: float = ..., seed: int | None = ...) -> Any: ...


def score_states(
    model: _Sampler,
    x_past: NDArray[np.floating],
    x_full: NDArray[np.floating],
    n_samples: int,
    seed: int = 0,
    truths: Sequence[NDArray[np.floating] | None] | None = None,
) -> EvalTable:
    """Table 3 on the given states with ``n_samples`` worlds each; seeded per state so runs compare exactly."""
    acc = Table3Accumulator(sample_counts_up_to(n_samples))
    for i in range(len(x_past)):
        samples = model.sample(np.asarray(x_past[i], np.float32), n_samples, seed=seed + i)
        truth = None if truths is None else truths[i]
        acc.add(np.asarray(samples), np.asarray(x_past[i]), np.asarray(x_full[i]), truth)
    return acc.table()


def score_buffer_states(
    model: _Sampler,
    buffer: _Buffer,
    ids: Sequence[int],
    n_samples: int,
    ns: Sequence[int],
    seed: int = 0,
    on_progress: Callable[[int, int], None] | None = None,
    chunk: int = 16,
) -> EvalTable:
    """Table 3 over buffer states, loaded ``chunk`` at a time so a whole split never sits in memory. State ``i`` is
    sampled with seed ``seed + i``, so two models are scored on identical noise. ``on_progress(done, total)``."""
    acc = Table3Accumulator(ns)
    for start in range(0, len(ids), chunk):
        batch = buffer.get(list(ids[start : start + chunk]))
        for i in range(len(batch.ids)):
            past = np.asarray(batch.x_past[i], np.float32)
            samples = model.sample(past, n_samples, seed=seed + start + i)
            acc.add(np.asarray(samples), past, np.asarray(batch.x_full[i], np.float32))
        if on_progress is not None:
            on_progress(min(start + chunk, len(ids)), len(ids))
    return acc.table()


def gate_metrics(table: EvalTable, n: int) -> dict[str, float | None]:
    """The numbers the promotion gate compares, from one evaluation table."""
    n = max(m for m in table.ns if m <= n)
    return {f"{row}@{n}": table.value(row, n) if row in table.rows else None for row in GATE_ROWS}


@dataclass(frozen=True)
class GateDecision:
    promote: bool
    reason: str


def promotion_gate(
    candidate: dict[str, float | None], current: dict[str, float | None] | None, margin_points: float
) -> GateDecision:
    """Promote when, on every gate metric, the candidate is not worse than the current model by more than the margin
    (IoU points). Without a current model, or metrics it lacks, the candidate wins by default."""
    if current is None:
        return GateDecision(True, "no current model")
    worse: list[str] = []
    for key, value in candidate.items():
        base = current.get(key)
        if base is None:
            continue
        if value is None:
            worse.append(f"{key} undefined (current {base:.2f})")
        elif value < base - margin_points:
            worse.append(f"{key} {value:.2f} < {base:.2f} - {margin_points:.2f}")
    if worse:
        return GateDecision(False, "worse than the current model: " + "; ".join(worse))
    return GateDecision(True, "not worse than the current model beyond the margin")
