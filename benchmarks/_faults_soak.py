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
import math
import os
import time
from collections.abc import Callable, Sequence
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
    # The same, each process's own; like the memory series, NaN once a process has exited, so every series keeps
    # one value per sample.
    open_files_by_process: dict[str, list[float]] = field(default_factory=dict)
    connections: list[int] = field(default_factory=list)
    folder_mb: list[float] = field(default_factory=list)

    def exited(self) -> dict[str, float]:
        """Processes that stopped answering before the end, and the minute of their last sample (their series end
        in NaN there; a process that exits mid-soak is a finding, not a reason to lose the other figures)."""
        out: dict[str, float] = {}
        for name, values in self.rss_mb.items():
            alive = [i for i, v in enumerate(values) if math.isfinite(v)]
            if alive and alive[-1] < len(self.t_s) - 1:
                out[name] = self.t_s[alive[-1]] / 60
        return out

    def figures(self) -> dict[str, float]:
        """Per process the RSS slope (MB/h) after warm-up, through the troughs of its windows; the ratio of the
        end level of open files and connections to their level just after warm-up (medians of windows); the data
        folders' growth. The module's docstring says why."""
        start = int(len(self.t_s) * WARM_UP_FRACTION)
        hours = [t / 3600 for t in self.t_s[start:]]
        out: dict[str, float] = {}
        for series, figure in ((self.rss_mb, "RSS slope MB/h"), (self.anon_mb, "anonymous memory slope MB/h")):
            for name, values in series.items():
                t, v = _finite_pairs(hours, values[start:])  # a process that exited has no samples after it
                if len(t) >= 2:
                    out[f"{name} {figure}"] = theil_sen_slope(*window_minima(t, v, RSS_WINDOWS))
        width = max(1, round(len(self.t_s) * LEVEL_FRACTION))
        # The sum of open files mixes the processes' phases (a worker holds ~25 in a job, ~16 between jobs), so
        # each process's own level is kept beside it: a leak raises one process's level, whatever the others do.
        levels = [("open files", self.open_files), ("database connections", self.connections)]
        levels += [(f"{name} open files", series) for name, series in self.open_files_by_process.items()]
        for name, series in levels:
            after = _finite(series[start : start + width])
            ending = _finite(series[-width:])
            level = float(np.median(after)) if after else float("nan")
            end = float(np.median(ending)) if ending else float("nan")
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
            files: dict[str, int] = {}
            for name, proc in stack.procs.items():
                rss = anon = float("nan")
                try:
                    if proc.poll() is None:
                        rss, anon = _status_mb(proc.pid, "VmRSS", "RssAnon")
                        files[name] = _open_files(proc.pid)
                except OSError:  # it exited between the poll and the read
                    files.pop(name, None)
                samples.rss_mb.setdefault(name, []).append(rss)
                samples.anon_mb.setdefault(name, []).append(anon)
                samples.open_files_by_process.setdefault(name, []).append(files.get(name, float("nan")))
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


def _finite(values: Sequence[float]) -> list[float]:
    return [v for v in values if math.isfinite(v)]


def _finite_pairs(t: Sequence[float], values: Sequence[float]) -> tuple[list[float], list[float]]:
    """The ``(t, value)`` pairs whose value is finite, as two lists (a series shorter than ``t``, written before
    exited processes were kept as NaN, pairs with its prefix)."""
    pairs = [(x, v) for x, v in zip(t, values, strict=False) if math.isfinite(v)]
    return [x for x, _ in pairs], [v for _, v in pairs]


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
