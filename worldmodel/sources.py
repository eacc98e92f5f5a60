"""An in-memory :class:`~worldmodel.train.BatchSource` over arrays of states, reproducible across resume and DDP.

Step k draws one global batch of ``world_size × batch_size`` indices from a generator seeded by (seed, k) and
rank r takes its slice, so a 2-process run sees exactly the batches a 1-process run of twice the batch size
would, and a resumed run sees the batches an uninterrupted one would. Optional random 90° rotations (the
paper's training-time augmentation) are drawn from the same generator.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from worldmodel.train import TrainBatch


class ArrayBatchSource:
    """Batches from ``x_past`` / ``x_target`` arrays (S, C, H, W); ``target_mask`` (S, H, W) optional."""

    def __init__(
        self,
        x_past: NDArray[np.float32],
        x_target: NDArray[np.float32],
        target_mask: NDArray[np.bool_] | None = None,
        ids: Sequence[int] | None = None,
        seed: int = 0,
        rotate90: bool = False,
    ) -> None:
        if len(x_past) != len(x_target) or len(x_past) == 0:
            raise ValueError("x_past and x_target must hold the same, non-zero number of states")
        self.x_past = x_past
        self.x_target = x_target
        self.target_mask = target_mask
        self.ids = list(ids) if ids is not None else list(range(len(x_past)))
        self.seed = seed
        self.rotate90 = rotate90
        self.rank, self.world_size, self.step = 0, 1, 0
        self.reported: list[tuple[list[int], list[float]]] = []

    def prepare(self, rank: int, world_size: int, start_step: int) -> None:
        self.rank, self.world_size, self.step = rank, world_size, start_step

    def next_batch(self, batch_size: int) -> TrainBatch:
        rng = np.random.default_rng([self.seed, self.step])
        self.step += 1
        picks = rng.integers(0, len(self.x_past), size=batch_size * self.world_size)
        turns = rng.integers(0, 4, size=batch_size * self.world_size) if self.rotate90 else None
        mine = slice(self.rank * batch_size, (self.rank + 1) * batch_size)
        idx = picks[mine]
        past = self.x_past[idx].astype(np.float32, copy=True)
        target = self.x_target[idx].astype(np.float32, copy=True)
        mask = self.target_mask[idx].copy() if self.target_mask is not None else None
        if turns is not None:
            for j, k in enumerate(turns[mine]):
                past[j] = np.rot90(past[j], int(k), axes=(1, 2))
                target[j] = np.rot90(target[j], int(k), axes=(1, 2))
                if mask is not None:
                    mask[j] = np.rot90(mask[j], int(k))
        return TrainBatch(ids=[self.ids[i] for i in idx], x_past=past, x_target=target, target_mask=mask)

    def report_losses(self, ids: Sequence[int], losses: Sequence[float]) -> None:
        # Kept for inspection (tests, benchmarks); a replay-backed source forwards them to the buffer.
        self.reported.append((list(ids), list(losses)))
        del self.reported[:-100]
