"""One ingestion worker's throughput with the buffer's blobs in a SeaweedFS bucket against the local blob folder, in
one run, and what an ingested minute of driving costs the shared parts: PostgreSQL rows and object-store requests.

A simulated drive of known length (the simulator's default sensor: 64 beams, 1,800 columns, 10 Hz) goes through
``ingest_into_buffer`` with the default settings (KISS-ICP odometry, 64² samples, batches of ``replay.insert_batch``)
into a fresh PostgreSQL database on 127.0.0.1, once per store. Figures: simulated drive minutes per wall minute (the
local folder is the baseline), PostgreSQL rows added per ingested minute (``count(*)`` of every table after the
ingestion less before it: the real tables, not an estimate) and object-store requests per sample (counted by a
wrapper around the bucket, ``benchmarks._counting_store``). An upload through the API adds one ``jobs`` row and
one multipart upload of the log (start, 8 MiB parts, completion) besides; a worker on another host one GET of it.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

from sqlalchemy import Engine, func, inspect, select, table

from benchmarks._counting_store import CountingStore
from benchmarks._results import record
from benchmarks._setup import scratch_database
from replay.buffer import BufferConfig, ReplayBuffer
from service.ingestion import ingest_into_buffer
from service.settings import load_settings
from storage import ObjectStore, open_store
from storage.seaweedfs import start_seaweedfs

PG_ADMIN_URL = os.environ.get("PWM_TEST_PG_ADMIN_URL", "postgresql+psycopg://root@127.0.0.1:5432/postgres")


def row_counts(engine: Engine) -> dict[str, int]:
    """``count(*)`` of every table in the database."""
    with engine.connect() as conn:
        return {
            name: int(conn.scalar(select(func.count()).select_from(table(name))) or 0)
            for name in inspect(conn).get_table_names()
        }


def _ingest(work: Path, drive: Path, blobs: Path | ObjectStore) -> tuple[float, int, dict[str, int]]:
    """(wall seconds, samples, rows added per table) of one ingestion of ``drive`` into a fresh database."""
    with scratch_database(PG_ADMIN_URL) as url:
        settings = load_settings(data_dir=work, database_url=url)
        with ReplayBuffer(url, blobs, BufferConfig(val_fraction=settings.replay.val_fraction)) as buffer:
            before = row_counts(buffer.engine)
            start = time.perf_counter()
            report = ingest_into_buffer(drive, buffer, settings)
            wall = time.perf_counter() - start
            after = row_counts(buffer.engine)
    added = {name: after[name] - before.get(name, 0) for name in after if after[name] != before.get(name, 0)}
    return wall, report.samples, added


def main(quick: bool) -> None:
    from sim.log import SimConfig, simulate_log

    duration_s = 10.0 if quick else 40.0
    work = Path(tempfile.mkdtemp(prefix="pwm-bench-ingest-scale-"))
    try:
        drive = work / "drive.mcap"
        simulate_log(drive, SimConfig(seed=3, world="suburban", duration_s=duration_s))
        local = _ingest(work / "local", drive, work / "local" / "blobs")
        with start_seaweedfs(work / "seaweedfs") as server:
            bucket = open_store(f"s3://{server.bucket}/bench", local_root=work, **server.connection())
            counted = CountingStore(bucket.child("blobs"))
            s3 = _ingest(work / "s3", drive, counted)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    minutes = duration_s / 60.0
    rate_local, rate_s3 = minutes / (local[0] / 60.0), minutes / (s3[0] / 60.0)
    note = f"a {duration_s:.0f} s simulated drive (suburban, 64 beams), default settings, PostgreSQL"
    record(
        "ingestion (S3, SeaweedFS)",
        rate_s3,
        "drive min / wall min",
        baseline="local folder",
        baseline_value=rate_local,
        note=note,
    )
    rows = sum(s3[2].values())
    record(
        "PostgreSQL rows per ingested minute",
        rows / minutes,
        "rows/min",
        baseline="samples per ingested minute",
        baseline_value=s3[1] / minutes,
        note=f"{s3[2]} added for {s3[1]} samples",
    )
    per_sample = counted.total() / max(1, s3[1])
    record(
        "object-store requests per ingested sample",
        per_sample,
        "requests",
        baseline="samples",
        baseline_value=s3[1],
        note=str(dict(counted.counts)),
    )
    print(
        f"ingestion  S3 {rate_s3:5.2f} drive min/wall min   local {rate_local:5.2f}   ratio {rate_s3 / rate_local:.2f}"
        f"   ({s3[1]} samples; local {local[0]:.1f} s, S3 {s3[0]:.1f} s of wall; {note})"
    )
    print(
        f"PostgreSQL rows per ingested minute: {rows / minutes:.0f} ({s3[2]} for {s3[1]} samples, "
        f"{s3[1] / minutes:.0f} samples per minute of driving); local run added {local[2]}"
    )
    print(f"object-store requests per ingested sample: {per_sample:.2f} ({dict(counted.counts)} in all)")
