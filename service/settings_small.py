"""A small settings preset: the tiny model on 64² grids and rounds of a few steps, so that a whole continual-learning
round (ingestion, pseudo ground truth, fine-tune, evaluation, promotion) runs in seconds on two cores.

The service's loop tests and the fault benchmark run the service under it, each merging in what it needs
(``small_loop_sections``); a model trained under it is no use for driving.
"""

from __future__ import annotations

from typing import Any

# Small enough to be quick, large enough that every log yields samples: 8 s at ~10 m/s is ~80 m of road, and 20 m
# windows leave ~40 m of sample positions.
SMALL_LOOP: dict[str, dict[str, Any]] = {
    "perception": {"grid_size": 64, "past_m": 20.0, "future_m": 20.0, "memory_m": 60.0, "stride_m": 2.0},
    "worldmodel": {"preset": "tiny", "batch_size": 4, "device": "cpu", "num_threads": 1},
    "scheduler": {
        "min_new_samples": 4,
        "steps_per_round": 4,
        "bootstrap_steps": 6,
        "stage1_steps_per_round": 2,
        "checkpoint_every": 2,
        "eval_samples": 2,
        "eval_max_states": 4,
        # 100 IoU points: every candidate is promoted. What runs under this preset is the plumbing of a round;
        # the gate has tests of its own.
        "promotion_margin": 1.0,
        "lease_s": 3.0,
        "heartbeat_s": 0.5,
        "poll_s": 0.2,
        "idle_training": False,  # rounds come from new drives only, so they can be counted
    },
    # A round's jobs without the road labeller's (it has tests of its own).
    "road_labeller": {"mode": "geometric"},
    # Stage 1 trains two steps a round here, so scoring its prior modes on the product's 256 holdout pairs would
    # dominate every round.
    "pseudo_gt": {"mode_score_states": 4, "structure_batch": 4, "texture_batch": 4, "regenerate_batch": 8},
}


def small_loop_sections(**overrides: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """``SMALL_LOOP``'s sections with each of ``overrides`` merged over its own (a section it lacks is added), for
    ``load_settings(**sections)``."""
    return {**SMALL_LOOP, **{name: {**SMALL_LOOP.get(name, {}), **values} for name, values in overrides.items()}}
