"""Run by ``torchrun --nproc_per_node 2`` from test_train.py: two training steps of the tiny preset on gloo.

Usage: ddp_worker.py OUT_DIR BATCH_PER_PROCESS STEPS
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tests.worldmodel.roads import road_dataset  # noqa: E402
from worldmodel.sources import ArrayBatchSource  # noqa: E402
from worldmodel.train import TrainConfig, train_world_model  # noqa: E402


def ddp_config(batch_size: int, steps: int) -> TrainConfig:
    # A large lr and no warm-up make the steps move the weights far enough to tell apart.
    return TrainConfig(
        preset="tiny", steps=steps, batch_size=batch_size, lr=1e-3, warmup_steps=0, checkpoint_every=0, num_threads=1
    )


def ddp_source() -> ArrayBatchSource:
    past, full, _ = road_dataset(8, seed=11)
    return ArrayBatchSource(past, full, seed=5, rotate90=True)


def main() -> None:
    out_dir, batch, steps = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
    torch.set_num_threads(1)
    result = train_world_model(ddp_source(), ddp_config(batch, steps), out_dir)
    if torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()
    print(f"rank done step={result.step}")


if __name__ == "__main__":
    main()
