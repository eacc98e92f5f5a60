"""A drive log into the replay buffer: hash, register, stream samples in committed batches, record the outcome.

Batches are committed as they fill, so a killed ingestion keeps what it committed; running again on the same
bytes finds the log by its sha256, asks the buffer which frames it already holds and skips composing those
samples (the buffer's content hash would refuse duplicates anyway, this just saves the work).
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Callable
from dataclasses import asdict, fields, replace
from pathlib import Path
from typing import Any, Protocol

from durable import is_disk_full
from perception.frames import parse_extrinsics
from perception.geometry import SampleGeometry
from perception.grid import GridSpec
from perception.ingest import IngestConfig, IngestReport, ingest_log
from perception.labels import LabelMap
from perception.road_features import RoadLabeller
from perception.sample import BevSample
from replay.records import LogRecord
from service.errors import JobInterruptedError
from service.ingest_progress import MonotonicProgress
from service.settings import Settings
from service.uploads import CorruptUploadError

log = logging.getLogger(__name__)

_HASH_BLOCK = 1 << 20


class SampleSink(Protocol):
    """The part of ``replay.buffer.ReplayBuffer`` ingestion uses."""

    def register_log(
        self, sha256: str, original_name: str, size_bytes: int, path: str | None = None, world: str | None = None
    ) -> LogRecord: ...

    def add(self, log_id: int, samples: list[BevSample]) -> list[int]: ...

    def frame_indices(self, log_id: int) -> set[int]: ...

    def update_log(self, log_id: int, **fields: Any) -> LogRecord: ...


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as stream:
        while block := stream.read(_HASH_BLOCK):
            digest.update(block)
    return digest.hexdigest()


# Every perception setting is the IngestConfig field of its name, except the ones the factory composes into one
# (these). A new setting that is neither fails the test that builds a config from every setting, instead of being
# silently ignored.
_COMPOSED = {"grid_size", "extent_m", "road_labels", "dynamic_labels", "dropped_labels", "extrinsics"}


def get_ingest_config(settings: Settings, **overrides: Any) -> IngestConfig:
    """The ingestion config the settings describe; ``overrides`` (IngestConfig fields) win, None ones ignored."""
    p = settings.perception
    names = {f.name for f in fields(IngestConfig)}
    values: dict[str, Any] = {}
    for key, value in p.model_dump().items():
        if key in _COMPOSED:
            continue
        if key not in names:
            raise TypeError(f"perception setting {key!r} has no IngestConfig field")
        values[key] = value
    values["grid"] = GridSpec(p.grid_size, p.extent_m)
    values["icp_threads"] = settings.threads.ingestion or 0  # the ingestion's share of the cores (0: KISS-ICP's)
    values["label_map"] = LabelMap.from_lists(p.road_labels, p.dynamic_labels, p.dropped_labels)
    values["extrinsics"] = parse_extrinsics(p.extrinsics) if p.extrinsics is not None else None
    values.update({k: v for k, v in overrides.items() if v is not None})
    return IngestConfig(**values)


def sample_geometry(settings: Settings) -> SampleGeometry:
    """The BEV geometry the settings ingest with (``IngestConfig.geometry``: a past window is capped at
    ``memory_m``): the one derivation of it from settings, which training, its buffer check and the API's state
    size limit all use."""
    return get_ingest_config(settings).geometry


def ingest_into_buffer(
    path: str | Path,
    buffer: SampleSink,
    settings: Settings,
    *,
    topic: str | None = None,
    pose_topic: str | None = None,
    on_progress: Callable[[int, int | None], None] | None = None,
    skip_existing: bool = True,
    config: IngestConfig | None = None,
    road_labeller: RoadLabeller | None = None,
    expected_sha256: str | None = None,
) -> IngestReport:
    """Ingest one MCAP log into ``buffer``; the log row ends ``ok``, ``partial``, ``too_short``, ``refused`` (not
    one usable point cloud; ``error`` says why) or ``failed`` (then re-raised). ``topic`` / ``pose_topic`` name the
    cloud and pose topics (else the config's, else the log's only one). ``road_labeller`` labels clouds without
    labels (else the geometric fallback does). ``expected_sha256``: the digest the log was accepted with (an
    upload's); bytes that hash otherwise are ``CorruptUploadError`` before anything is registered, since a log is
    known by its hash and other bytes would be another log."""
    path = Path(path)
    size = path.stat().st_size
    sha256 = file_sha256(path)
    if expected_sha256 is not None and sha256 != expected_sha256:
        raise CorruptUploadError(f"the stored upload {path} does not match its sha256 {expected_sha256[:12]}")
    record = buffer.register_log(sha256, path.name, size, path=str(path.resolve()))
    cfg = config or get_ingest_config(settings)
    cfg = replace(
        cfg,
        topic=topic or cfg.topic,
        pose_topic=pose_topic or cfg.pose_topic,
        log_name=cfg.log_name or path.name,
        road_labeller=road_labeller or cfg.road_labeller,
    )
    done: set[int] = set()
    if skip_existing:
        done = buffer.frame_indices(record.id)
        if done:
            log.info("%s: %d samples already stored; skipping those frames", path.name, len(done))
        cfg = cfg.with_skips(frozenset(done))
    # A resumed ingestion re-reads the frames an earlier attempt covered: its progress starts where that one was.
    tracker = MonotonicProgress(
        buffer,
        record.id,
        on_progress,
        floor_frames=(record.frames or 0) if done else 0,
        floor_progress=float(record.progress or 0.0) if done else 0.0,
    )
    buffer.update_log(record.id, status="ingesting", error=None, progress=tracker.progress)
    batch: list[BevSample] = []
    stored = 0
    try:
        run = ingest_log(path, cfg, on_progress=tracker)
        expected = run.expected_frames
        with run:
            for sample in run:
                batch.append(sample)
                if len(batch) >= settings.replay.insert_batch:
                    stored += len(buffer.add(record.id, batch))
                    batch = []
                    frames = max(run.report.frames_read, tracker.frames)
                    buffer.update_log(record.id, frames=frames, progress=tracker.fraction(frames, expected))
            if batch:
                stored += len(buffer.add(record.id, batch))
        report = run.report
    except JobInterruptedError:
        if batch:
            stored += len(buffer.add(record.id, batch))
        # Its job is back in the queue and resumes after the frames stored: waiting, not failed.
        buffer.update_log(record.id, status="queued", error=None)
        raise
    except Exception as exc:
        if is_disk_full(exc):
            # Its job is postponed (service.worker) and resumes after the frames stored: waiting, not failed.
            buffer.update_log(record.id, status="queued", error=None)
            raise
        if batch:  # keep what was composed before the failure
            stored += len(buffer.add(record.id, batch))
        buffer.update_log(record.id, status="failed", error=f"{type(exc).__name__}: {exc}")
        raise
    # "too_short" is a final status of its own: the log was read, but its path never covered one sample.
    buffer.update_log(
        record.id,
        status=report.status,
        frames=report.frames_read,
        frames_skipped=sum(report.frames_skipped.values()),
        path_length_m=float(report.path_length_m),
        progress=1.0,
        error=report.error,
        info={**report.model_dump(mode="json"), "stored": stored, "geometry": asdict(cfg.geometry)},
    )
    log.info("%s: %d samples stored (%s)", path.name, stored, report.status)
    return report
