"""The fault benchmark's uploads: short simulated drives, generated once into a cache folder, each with the frame
indices of the samples an undisturbed ingestion makes of it (the reference "exactly once" is checked against)."""

from __future__ import annotations

import itertools
import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from service.ingestion import get_ingest_config
from service.settings import Settings

DURATION_S = 10.0  # ingestion takes seconds: long enough for a fault to land inside it


@dataclass(frozen=True)
class Drive:
    path: Path
    frames: frozenset[int]  # frame index of every sample an undisturbed ingestion stores


def _reference_frames(path: Path, settings: Settings) -> list[int]:
    from perception.ingest import ingest_log

    with ingest_log(path, get_ingest_config(settings)) as run:
        return sorted(int(sample.meta.frame_index) for sample in run)


def drives(cache: Path, settings: Settings) -> Iterator[Drive]:
    """Drives of seeds 1000, 1001, ... from ``cache``, each made and measured the first time it is asked for (a
    run takes as many as its faults need: rounds start only on new training samples)."""
    from sim.log import SimConfig, simulate_log

    cache.mkdir(parents=True, exist_ok=True)
    for seed in itertools.count(1000):
        stem = cache / f"drive-{seed}-{DURATION_S:g}s"
        path, reference = Path(f"{stem}.mcap"), Path(f"{stem}.frames.json")
        if not (path.is_file() and reference.is_file()):
            config = SimConfig(
                seed=seed, world="grid", duration_s=DURATION_S, beams=16, columns=720, moving_cars=4, size_m=300.0
            )
            simulate_log(path, config)
            reference.write_text(json.dumps(_reference_frames(path, settings)))
        yield Drive(path, frozenset(json.loads(reference.read_text())))
