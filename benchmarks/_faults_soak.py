"""The soak: the fault benchmark's stack under the same load and no fault, sampled every ``every_s`` for its
resident memory (each process, and its anonymous part), open files (each process), database connections and the
data folders' size.

Read from ``/proc`` (Linux) and ``pg_stat_activity``. The figures of issue 31: the RSS slope in MB per hour after
warm-up (target <= 5), and open files and connections at the end within 10 % of their level after warm-up.

How each is read, so that the phase the run happens to end in does not decide it (:meth:`SoakRecord.figures`):

* The RSS slope is the Theil–Sen slope (the median of all pairwise slopes) through the lowest sample of each of
  ``RSS_WINDOWS`` equal windows after warm-up. A worker's RSS is a sawtooth (it rises through a training round and
  falls after), so a least-squares line through every sample, as before, was decided by whether the run stopped on
  a tooth or in a trough (one soak: -72 and +9 MB/h for two identical workers); the troughs are the level a process
  returns to, and their trend is the growth.
* Open files and connections are levels: the median of the samples in the first ``LEVEL_FRACTION`` of the run after
  warm-up, against the median of its last ``LEVEL_FRACTION``. One last sample against three after warm-up, as
  before, read what a worker happened to have open at those instants (0.47 in one soak). Open files are read for
  the stack as a whole and for each process.

:func:`soak` also writes the raw series (``SERIES_FILE``), so a figure can be read again another way.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from sqlalchemy import create_engine, text

from benchmarks._faults_stack import Stack
from benchmarks._results import RESULTS_DIR, record
from benchmarks._slopes import theil_sen_slope, window_minima
from durable.atomic import write_file_atomically
from service.retention import folder_bytes

WARM_UP_FRACTION = 0.2
RSS_WINDOWS = 8  # windows after warm-up, each a trough: a 30-minute soak's are 3 minutes, longer than a round
LEVEL_FRACTION = 0.1  # of the run's samples, for a level just after warm-up and one at the end
SERIES_FILE = RESULTS_DIR / "series" / "faults_soak.json"  # a subfolder: benchmarks.measurements reads *.json only


def _status_mb(pid: int, *fields: str) -> list[float]:
    """``fields`` of ``/proc/PID/status`` (kB there) in MB, NaN where absent."""
    found = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in fields:
            found[key] = int(value.split()[0]) / 1024
    return [found.get(f, float("nan")) for f in fields]


def _open_files(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


@dataclass
class SoakRecord:
    t_s: list[float] = field(default_factory=list)
    rss_mb: dict[str, list[float]] = field(default_factory=dict)
    # RSS's anonymous part (heap and other private memory; the rest is mapped files: libraries, checkpoints): a
    # growth there is the allocator's, one outside it mapped files kept.
    anon_mb: dict[str, list[float]] = field(default_factory=dict)
    open_files: list[int] = field(default_factory=list)  # all the stack's processes together
    open_files_by_process: dict[str, list[int]] = field(default_factory=dict)  # the same, each process's own
    connections: list[int] = field(default_factory=list)
    folder_mb: list[float] = field(default_factory=list)

    def figures(self) -> dict[str, float]:
        """Per process the RSS slope (MB/h) after warm-up, through the troughs of its windows; the ratio of the
        end level of open files and connections to their level just after warm-up (medians of windows); the data
        folders' growth. The module's docstring says why."""
        start = int(len(self.t_s) * WARM_UP_FRACTION)
        hours = [t / 3600 for t in self.t_s[start:]]
        out: dict[str, float] = {}
        for name, values in self.rss_mb.items():
            if len(hours) >= 2:
                t_min, rss_min = window_minima(hours, values[start:], RSS_WINDOWS)
                out[f"{name} RSS slope MB/h"] = theil_sen_slope(t_min, rss_min)
        for name, values in self.anon_mb.items():
            if len(hours) >= 2:
                t_min, anon_min = window_minima(hours, values[start:], RSS_WINDOWS)
                out[f"{name} anonymous memory slope MB/h"] = theil_sen_slope(t_min, anon_min)
        width = max(1, round(len(self.t_s) * LEVEL_FRACTION))
        # The sum of open files mixes the processes' phases (a worker holds ~25 in a job, ~16 between jobs), so
        # each process's own level is kept beside it: a leak raises one process's level, whatever the others do.
        levels = [("open files", self.open_files), ("database connections", self.connections)]
        levels += [(f"{name} open files", series) for name, series in self.open_files_by_process.items()]
        for name, series in levels:
            after = series[start : start + width]
            level = float(np.median(after)) if after else float("nan")
            end = float(np.median(series[-width:])) if after else float("nan")
            out[f"{name} end / after warm-up"] = end / level if level else float("nan")
        out["data folders MB growth"] = self.folder_mb[-1] - self.folder_mb[start] if self.folder_mb else 0.0
        return out

    def write_series(self, path: Path) -> None:
        """The raw samples as JSON (seconds since the start; RSS per process in MB; counts; folder MB)."""
        path.parent.mkdir(parents=True, exist_ok=True)
        series = {
            "every sample": "t_s, then one value per sample in each series",
            "warm_up_fraction": WARM_UP_FRACTION,
            "t_s": self.t_s,
            "rss_mb": self.rss_mb,
            "anon_mb": self.anon_mb,
            "open_files": self.open_files,
            "open_files_by_process": self.open_files_by_process,
            "connections": self.connections,
            "folder_mb": self.folder_mb,
        }
        write_file_atomically(path, json.dumps(series, indent=1) + "\n")

    @classmethod
    def read_series(cls, path: Path) -> SoakRecord:
        """What :meth:`write_series` wrote."""
        data = json.loads(path.read_text())
        return cls(
            t_s=data["t_s"],
            rss_mb=data["rss_mb"],
            anon_mb=data.get("anon_mb", {}),  # these two are not in series written before they were recorded
            open_files=data["open_files"],
            open_files_by_process=data.get("open_files_by_process", {}),
            connections=data["connections"],
            folder_mb=data["folder_mb"],
        )


def soak(
    stack: Stack,
    minutes: float,
    every_s: float = 10.0,
    on_sample: Callable[[], None] | None = None,
    series_file: Path | None = SERIES_FILE,
) -> SoakRecord:
    """Sample the running stack for ``minutes`` (``on_sample`` runs between samples: the uploads of the load); the
    raw series go to ``series_file`` at the end, however the run ends."""
    engine = create_engine(stack.database_url, pool_pre_ping=True)
    samples = SoakRecord()
    start = time.monotonic()
    try:
        while time.monotonic() - start < minutes * 60:
            samples.t_s.append(time.monotonic() - start)
            pids = {name: proc.pid for name, proc in stack.procs.items() if proc.poll() is None}
            for name, pid in pids.items():
                rss, anon = _status_mb(pid, "VmRSS", "RssAnon")
                samples.rss_mb.setdefault(name, []).append(rss)
                samples.anon_mb.setdefault(name, []).append(anon)
            files = {name: _open_files(pid) for name, pid in pids.items()}
            for name, count in files.items():
                samples.open_files_by_process.setdefault(name, []).append(count)
            samples.open_files.append(sum(files.values()))
            with engine.connect() as conn:
                query = text("SELECT count(*) FROM pg_stat_activity WHERE datname = 'pwm'")
                samples.connections.append(int(conn.execute(query).scalar_one()) - 1)  # not this one
            samples.folder_mb.append(sum(folder_bytes(stack.folder(name)) for name in stack.procs) / 2**20)
            if on_sample is not None:
                on_sample()
            time.sleep(max(0.0, every_s - (time.monotonic() - start - samples.t_s[-1])))
    finally:
        engine.dispose()
        if series_file is not None:
            samples.write_series(series_file)
    return samples


def record_soak(soaked: SoakRecord, minutes: float) -> None:
    """Keep the soak's figures with issue 31's targets as their baselines (the reliability page's soak table)."""
    record("soak minutes", minutes, "min", baseline="asked", baseline_value=minutes)
    for name, value in soaked.figures().items():
        if name.endswith("anonymous memory slope MB/h"):  # what part of the RSS slope is the heap's: no target
            record(f"soak {name.removesuffix(' MB/h')}", value, "MB/h", baseline="none", baseline_value=None)
        elif name.endswith("RSS slope MB/h"):
            record(f"soak {name.removesuffix(' MB/h')}", value, "MB/h", baseline="at most", baseline_value=5.0)
        elif name.endswith("end / after warm-up"):
            record(f"soak {name}", value, "ratio", baseline="within 10 % of", baseline_value=1.0)
        else:
            record(f"soak {name.removesuffix(' MB growth')} growth", value, "MB", baseline="none", baseline_value=None)
