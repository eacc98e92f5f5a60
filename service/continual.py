"""The pieces of a continual-learning round that are policy, not plumbing: the replay mix, the fixed
validation set, and the promotion gate.

Replay is what keeps the model from forgetting older drives: each fine-tuning batch holds a share
(``new_fraction``) of the round's new samples and fills the rest from the whole training split with the configured
sampling strategy. With ``new_fraction = 1`` the round sees only new data (the "no replay" arm of the forgetting
benchmark). Under the ``prioritized`` strategy the replayed share carries importance-sampling weights, with the
exponent annealed from ``beta_start`` to 1 over the round, and the loss weighs each sample by them (new samples,
drawn uniformly from the round's own, weigh 1).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from service.errors import NonFiniteSamplesError, NotFoundError
from worldmodel.metrics import EvalTable, Table3Accumulator, sample_counts_up_to
from worldmodel.train import TrainBatch

log = logging.getLogger(__name__)

_SOURCE_REDRAWS = 20  # draws to fill a batch when some label sources are left out (weight 0)

# The gate's metric: mean-of-N road IoU on cells unobserved in x_past (what the model exists to imagine), with
# all-region IoU as a second guard so a candidate cannot trade the seen world for the unseen one.
GATE_ROWS = ("mean_unobserved", "mean_all")


class _Buffer(Protocol):
    def sample(
        self,
        batch_size: int,
        strategy: str = ...,
        split: str = ...,
        rng: Any = ...,
        *,
        priority_beta: float | None = ...,
    ) -> Any: ...

    def get(self, ids: Sequence[int], *, skip_quarantined: bool = ...) -> Any: ...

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
        beta_start: float = 0.4,
        anneal_steps: int = 1,
        source_weights: Mapping[str, float] | None = None,
    ) -> None:
        if not 0.0 <= new_fraction <= 1.0:
            raise ValueError(f"new_fraction must be in [0, 1], got {new_fraction}")
        if not 0.0 <= beta_start <= 1.0:
            raise ValueError(f"beta_start must be in [0, 1], got {beta_start}")
        self.buffer = buffer
        self.new_ids = np.asarray(list(new_ids), dtype=np.int64)
        self.new_fraction = new_fraction
        self.strategy = strategy
        self.seed = seed
        self.augment = augment
        self.rng = np.random.default_rng(seed)
        self.rank, self.world_size = 0, 1
        self.beta_start = beta_start
        self.anneal_steps = max(1, anneal_steps)
        self.step = 0
        self.drawn_new = 0
        self.drawn_replay = 0
        # Loss weight per label source ("labels", "learned", "geometric"); 0 leaves that source out entirely.
        self.source_weights = dict(source_weights or {})
        if any(not (w >= 0.0) for w in self.source_weights.values()):
            raise ValueError(f"label source weights must be non-negative, got {self.source_weights}")

    def prepare(self, rank: int, world_size: int, start_step: int) -> None:
        self.rank, self.world_size = rank, world_size
        self.step = start_step

    def _rng_of_step(self) -> np.random.Generator:
        # Every batch's draws and augmentation are keyed by (seed, rank, world size, step): a run resumed at any
        # checkpoint draws exactly the batches the uninterrupted run draws, never a replay of earlier ones.
        return np.random.default_rng([self.seed, self.rank, self.world_size, self.step])

    def priority_beta(self) -> float:
        """The importance-sampling exponent of the current step: linear from ``beta_start`` to 1 at the last step
        (full correction by the end, when the bias of prioritised draws matters most; Schaul et al. 2016)."""
        progress = min(1.0, self.step / max(1, self.anneal_steps - 1))
        return self.beta_start + (1.0 - self.beta_start) * progress

    def split_counts(self, batch_size: int) -> tuple[int, int]:
        """How many of a batch come from the new samples and how many from replay."""
        if self.new_ids.size == 0:
            return 0, batch_size
        n_new = int(round(batch_size * self.new_fraction))
        return n_new, batch_size - n_new

    def next_batch(self, batch_size: int) -> TrainBatch:
        self.rng = self._rng_of_step()
        n_new, n_old = self.split_counts(batch_size)
        ids: list[int] = []
        pasts: list[NDArray[np.float32]] = []
        targets: list[NDArray[np.float32]] = []
        weights: list[NDArray[np.float32]] = []
        prioritized = self.strategy == "prioritized"

        def draw_new(n: int) -> Any:
            chosen = self.rng.choice(self.new_ids, size=n, replace=self.new_ids.size < n)
            # A quarantined sample (its blob failed its sha256) is left out; the shortfall is drawn again.
            return self.buffer.get([int(i) for i in chosen], skip_quarantined=True)

        def draw_old(n: int) -> Any:
            if prioritized:
                beta = self.priority_beta()
                return self.buffer.sample(n, strategy=self.strategy, split="train", rng=self.rng, priority_beta=beta)
            return self.buffer.sample(n, strategy=self.strategy, split="train", rng=self.rng)

        for n, draw, importance in ((n_new, draw_new, False), (n_old, draw_old, prioritized)):
            if not n:
                continue
            got_ids, past, target, w = self._draw_weighted(draw, n, importance)
            ids += got_ids
            pasts.append(past)
            targets.append(target)
            weights.append(w)
        self.drawn_new += n_new
        self.drawn_replay += n_old
        self.step += 1
        x_past = np.concatenate(pasts)
        x_target = np.concatenate(targets)
        if self.augment is not None:
            x_past, x_target = self._augment_pairs(x_past, x_target)
        # Uniform strategies leave the loss an unweighted mean (None), exactly as before weights existed.
        w = np.concatenate(weights)
        return TrainBatch(ids=ids, x_past=x_past, x_target=x_target, weights=None if np.all(w == 1.0) else w)

    def _draw_weighted(
        self, draw: Callable[[int], Any], n: int, importance: bool
    ) -> tuple[list[int], NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
        """``n`` samples from ``draw`` with their loss weights (importance weight times label-source weight);
        samples of a source weighted 0 are drawn again, a bounded number of times."""
        kept: list[tuple[int, NDArray[np.float32], NDArray[np.float32], float]] = []
        for _ in range(_SOURCE_REDRAWS):
            got = draw(n - len(kept))
            base = np.asarray(got.weights, np.float32) if importance else np.ones(len(got.ids), np.float32)
            for i, sample_id in enumerate(got.ids):
                w = float(base[i]) * self.source_weights.get(got.metas[i].labels_source, 1.0)
                if w > 0.0:
                    kept.append((int(sample_id), got.x_past[i], got.x_target[i], w))
            if len(kept) >= n:
                break
        if len(kept) < n:
            raise NotFoundError(
                f"could not draw {n} training samples whose label source has a positive weight "
                f"({self.source_weights}): the buffer holds too few of the sources training may use"
            )
        return (
            [k[0] for k in kept],
            np.stack([k[1] for k in kept]).astype(np.float32),
            np.stack([k[2] for k in kept]).astype(np.float32),
            np.asarray([k[3] for k in kept], np.float32),
        )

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


@dataclass(frozen=True)
class BufferScores:
    """Table 3 over buffer states, and the same per label source of the states (``labels``, ``learned``,
    ``geometric``): a model can look good on the road its labels call road and poor on another's."""

    table: EvalTable
    by_label_source: dict[str, EvalTable]


def score_buffer_states(
    model: _Sampler,
    buffer: _Buffer,
    ids: Sequence[int],
    n_samples: int,
    ns: Sequence[int],
    seed: int = 0,
    on_progress: Callable[[int, int], None] | None = None,
    chunk: int = 16,
) -> BufferScores:
    """Table 3 over buffer states, loaded ``chunk`` at a time so a whole split never sits in memory. State ``i`` is
    sampled with seed ``seed + i``, so two models are scored on identical noise. ``on_progress(done, total)``.
    A model that samples a non-finite value raises ``NonFiniteSamplesError``."""
    acc = Table3Accumulator(ns)
    per_source: dict[str, Table3Accumulator] = {}
    for start in range(0, len(ids), chunk):
        # Quarantined states are left out: every model scored on these ids skips the same ones.
        batch = buffer.get(list(ids[start : start + chunk]), skip_quarantined=True)
        for i in range(len(batch.ids)):
            past = np.asarray(batch.x_past[i], np.float32)
            samples = np.asarray(model.sample(past, n_samples, seed=seed + start + i))
            if not np.isfinite(samples).all():  # NaN reads as "not road" and would score as a plain miss
                raise NonFiniteSamplesError(f"state {batch.ids[i]}: the model sampled non-finite values")
            full = np.asarray(batch.x_full[i], np.float32)
            acc.add(samples, past, full)
            per_source.setdefault(batch.metas[i].labels_source, Table3Accumulator(ns)).add(samples, past, full)
        if on_progress is not None:
            on_progress(min(start + chunk, len(ids)), len(ids))
    return BufferScores(acc.table(), {source: a.table() for source, a in sorted(per_source.items())})


def gate_metrics(table: EvalTable, n: int) -> dict[str, float | None]:
    """The numbers the promotion gate compares, from one evaluation table."""
    n = max(m for m in table.ns if m <= n)
    return {f"{row}@{n}": table.value(row, n) if row in table.rows else None for row in GATE_ROWS}


def primary_metric(gate: dict[str, Any] | None) -> float | None:
    """The gate's first metric (mean-of-N IoU on unobserved cells): what "best model" and "improving" mean."""
    for key, value in (gate or {}).items():
        if key.startswith(f"{GATE_ROWS[0]}@") and isinstance(value, int | float):
            return float(value)
    return None


@dataclass(frozen=True)
class GateDecision:
    promote: bool
    reason: str


def promotion_gate(
    candidate: dict[str, float | None], best: dict[str, float | None] | None, margin_points: float
) -> GateDecision:
    """Promote when, on every gate metric, the candidate is not worse than the best promoted model by more than the
    margin (IoU points). Comparing with the best, not the current model, is what keeps many "within the margin"
    promotions from adding up to a decline: the served model never falls more than one margin below the best one.
    Without a promoted model to compare with, or metrics it lacks, the candidate wins by default."""
    if best is None:
        return GateDecision(True, "no promoted model to compare with")
    worse: list[str] = []
    for key, value in candidate.items():
        base = best.get(key)
        if base is None:
            continue
        if value is None:
            worse.append(f"{key} undefined (best {base:.2f})")
        elif value < base - margin_points:
            worse.append(f"{key} {value:.2f} < {base:.2f} - {margin_points:.2f}")
    if worse:
        return GateDecision(False, "worse than the best promoted model: " + "; ".join(worse))
    return GateDecision(True, "not worse than the best promoted model beyond the margin")
