"""The soak: the fault benchmark's stack under the same load and no fault, sampled every ``every_s`` for its
resident memory (each process), open files (each process), database connections and the data folders' size.

Read from ``/proc`` (Linux) and ``pg_stat_activity``. The figures of issue 31: the RSS slope in MB per hour after
warm-up (target <= 5), and open files and connections at the end within 10 % of their level after warm-up.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from sqlalchemy import create_engine, text

from benchmarks._faults_stack import Stack
from benchmarks._results import record
from service.retention import folder_bytes

WARM_UP_FRACTION = 0.2


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _open_files(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


@dataclass
class SoakRecord:
    t_s: list[float] = field(default_factory=list)
    rss_mb: dict[str, list[float]] = field(default_factory=dict)
    open_files: list[int] = field(default_factory=list)  # all the stack's processes together
    connections: list[int] = field(default_factory=list)
    folder_mb: list[float] = field(default_factory=list)

    def figures(self) -> dict[str, float]:
        """Per process the RSS slope (MB/h) after warm-up; the ratio of the last open files and connections to
        their mean level just after warm-up; the data folders' growth."""
        start = int(len(self.t_s) * WARM_UP_FRACTION)
        hours = np.asarray(self.t_s[start:]) / 3600
        out: dict[str, float] = {}
        for name, values in self.rss_mb.items():
            if len(hours) >= 2:
                out[f"{name} RSS slope MB/h"] = float(np.polyfit(hours, np.asarray(values[start:]), 1)[0])
        for name, series in (("open files", self.open_files), ("database connections", self.connections)):
            level = float(np.mean(series[start : start + 3])) if series[start:] else float("nan")
            out[f"{name} end / after warm-up"] = series[-1] / level if level else float("nan")
        out["data folders MB growth"] = self.folder_mb[-1] - self.folder_mb[start] if self.folder_mb else 0.0
        return out


def soak(
    stack: Stack, minutes: float, every_s: float = 10.0, on_sample: Callable[[], None] | None = None
) -> SoakRecord:
    """Sample the running stack for ``minutes`` (``on_sample`` runs between samples: the uploads of the load)."""
    engine = create_engine(stack.database_url, pool_pre_ping=True)
    samples = SoakRecord()
    start = time.monotonic()
    try:
        while time.monotonic() - start < minutes * 60:
            samples.t_s.append(time.monotonic() - start)
            pids = {name: proc.pid for name, proc in stack.procs.items() if proc.poll() is None}
            for name, pid in pids.items():
                samples.rss_mb.setdefault(name, []).append(_rss_mb(pid))
            samples.open_files.append(sum(_open_files(pid) for pid in pids.values()))
            with engine.connect() as conn:
                query = text("SELECT count(*) FROM pg_stat_activity WHERE datname = 'pwm'")
                samples.connections.append(int(conn.execute(query).scalar_one()) - 1)  # not this one
            samples.folder_mb.append(sum(folder_bytes(stack.folder(name)) for name in stack.procs) / 2**20)
            if on_sample is not None:
                on_sample()
            time.sleep(max(0.0, every_s - (time.monotonic() - start - samples.t_s[-1])))
    finally:
        engine.dispose()
    return samples


def record_soak(soaked: SoakRecord, minutes: float) -> None:
    """Keep the soak's figures with issue 31's targets as their baselines (the reliability page's soak table)."""
    record("soak minutes", minutes, "min", baseline="asked", baseline_value=minutes)
    for name, value in soaked.figures().items():
        if name.endswith("RSS slope MB/h"):
            record(f"soak {name.removesuffix(' MB/h')}", value, "MB/h", baseline="at most", baseline_value=5.0)
        elif name.endswith("end / after warm-up"):
            record(f"soak {name}", value, "ratio", baseline="within 10 % of", baseline_value=1.0)
        else:
            record(f"soak {name.removesuffix(' MB growth')} growth", value, "MB", baseline="none", baseline_value=None)
