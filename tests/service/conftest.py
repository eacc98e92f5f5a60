"""Fixtures for the continual-learning tests: short simulated drives (written once per session with the real
simulator and MCAP writer) and settings small enough that a whole round runs in seconds on two cores."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import yaml

from replay.buffer import assign_split
from service.ingestion import file_sha256
from service.settings import Settings, load_settings

PWM = Path(sys.executable).with_name("pwm")
REPO = Path(__file__).resolve().parents[2]

# Small enough to be quick, large enough that every log yields samples: 8 s at ~10 m/s is ~80 m of road,
# and 20 m windows leave ~40 m of sample positions.
LOOP_SETTINGS: dict[str, Any] = {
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
        "promotion_margin": 1.0,  # 100 IoU points: the loop tests check the plumbing, the gate has its own tests
        "lease_s": 3.0,
        "heartbeat_s": 0.5,
        "poll_s": 0.2,
        "idle_training": False,  # the loop tests count rounds; idle rounds have their own tests
    },
    # The loop tests count the round's jobs; the road labeller's jobs have their own tests (test_road_labeller).
    "road_labeller": {"mode": "geometric"},
    # Stage 1 trains two steps a round here, so scoring its prior modes on the product's 256 holdout pairs would
    # dominate every round; its quality has its own tests (tests/worldmodel).
    "pseudo_gt": {"mode_score_states": 4, "structure_batch": 4, "texture_batch": 4, "regenerate_batch": 8},
}


@dataclass(frozen=True)
class SimLogs:
    train: list[Path]
    val: list[Path]


@pytest.fixture(scope="session")
def sim_logs(tmp_path_factory: pytest.TempPathFactory) -> SimLogs:
    """Four training logs and one validation log (splits are assigned per log by content hash; seeds are tried
    in order until both kinds exist)."""
    from sim.log import SimConfig, simulate_log

    root = tmp_path_factory.mktemp("sim-logs")
    train: list[Path] = []
    val: list[Path] = []
    seed = 0
    while (len(train) < 4 or len(val) < 1) and seed < 40:
        path = root / f"drive-{seed}.mcap"
        simulate_log(
            path, SimConfig(seed=seed, world="grid", duration_s=8.0, beams=16, columns=720, moving_cars=4, size_m=300.0)
        )
        kind = train if assign_split(file_sha256(path), 0.2, 0) == "train" else val
        if (kind is train and len(train) < 4) or (kind is val and len(val) < 1):
            kind.append(path)
        seed += 1
    assert len(train) == 4 and len(val) == 1
    return SimLogs(train, val)


def loop_settings(data_dir: Path, database_url: str, **extra: Any) -> Settings:
    merged = {k: {**v, **extra.pop(k, {})} for k, v in LOOP_SETTINGS.items()}
    return load_settings(data_dir=data_dir, database_url=database_url, **merged, **extra)


def write_config(settings: Settings, path: Path) -> Path:
    """The settings as a YAML file, for worker subprocesses (``pwm --config``)."""
    data = settings.model_dump(mode="json")
    path.write_text(yaml.safe_dump(data))
    return path


def start_worker(config: Path, *args: str, log_file: Path | None = None) -> subprocess.Popen[bytes]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    out = log_file.open("ab") if log_file is not None else subprocess.DEVNULL
    return subprocess.Popen([str(PWM), "--config", str(config), "worker", *args], env=env, stdout=out, stderr=out)


def wait_for(pred: Callable[[], Any], timeout: float, what: str) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
