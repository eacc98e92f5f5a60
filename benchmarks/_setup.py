"""Set-up the benchmarks share: a PostgreSQL database of their own for one measurement, and synthetic BEV samples
for the replay-buffer and storage figures."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
from sqlalchemy import create_engine, text

from perception.grid import N_CHANNELS, Channel
from perception.sample import BevSample, SampleMeta


@contextmanager
def scratch_database(admin_url: str) -> Iterator[str]:
    """A new PostgreSQL database on ``admin_url``'s server, its URL yielded; dropped afterwards (with its open
    connections)."""
    name = f"pwm_bench_{uuid.uuid4().hex[:12]}"
    admin = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        yield admin_url.rsplit("/", 1)[0] + f"/{name}"
    finally:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


def road_sample(seed: int, size: int = 256) -> BevSample:
    """A plausible ``size``² sample: a winding road band, intensity where observed, unseen road at 0.5 elsewhere and
    the far part unseen in the past. Its lengths are those of a 256² grid scaled to ``size``, so a 256² sample is the
    one the replay figures in docs/measurements.md were measured on."""
    scale = size / 256
    rng = np.random.default_rng(seed)
    full = np.zeros((N_CHANNELS, size, size), dtype=np.float32)
    yy, xx = np.mgrid[0:size, 0:size]
    centre = size / 2 + 30 * scale * np.sin(yy / (40.0 * scale) + seed)
    road = np.abs(xx - centre) < (6 + (seed % 5)) * scale
    observed = (np.abs(xx - centre) < 60 * scale) & (yy > rng.integers(0, round(40 * scale)))
    full[Channel.ROAD] = np.where(observed, np.where(road, 0.93, 0.04), 0.5)
    intensity = np.round((0.25 + 0.5 * road + 0.1 * rng.random((size, size))) * 32) / 32
    full[Channel.INTENSITY] = np.where(observed, intensity, 0.0)
    full[Channel.OBSERVED] = observed
    full[Channel.INTENSITY_STD] = np.where(observed, 0.05, 0.0)
    full[Channel.ELEVATION] = np.where(observed, 0.5, 0.0)
    past = full.copy()
    jitter = round(20 * scale)
    cut = size // 2 + int(rng.integers(-jitter, jitter))
    for ch, unseen in ((Channel.ROAD, 0.5), (Channel.INTENSITY, 0.0), (Channel.OBSERVED, 0.0)):
        past[ch, :cut] = unseen
    trajectory = np.cumsum(rng.normal(size=(40, 3)), axis=0).astype(np.float32)
    meta = SampleMeta("bench.mcap", seed, seed * 100_000_000, (float(seed), 0.0, 0.0), "labels", "kiss-icp")
    return BevSample(past, full, trajectory, meta)
