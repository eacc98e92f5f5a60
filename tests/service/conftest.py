"""Fixtures for the continual-learning tests: short simulated drives (written once per session with the real
simulator and MCAP writer) and settings small enough that a whole round runs in seconds on two cores."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import yaml

from benchmarks._console import wait_until
from replay.buffer import assign_split
from service.ingestion import file_sha256
from service.settings import Settings, load_settings
from service.settings_small import small_loop_sections

PWM = Path(sys.executable).with_name("pwm")
REPO = Path(__file__).resolve().parents[2]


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


def loop_settings(data_dir: Path, database_url: str, **sections: dict[str, Any]) -> Settings:
    """The small preset (``service.settings_small``) over ``data_dir``, ``sections`` merged in."""
    return load_settings(data_dir=data_dir, database_url=database_url, **small_loop_sections(**sections))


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
    return wait_until(pred, timeout, what, AssertionError)
