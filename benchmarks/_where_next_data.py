"""The simulated drives of the where-next benchmark: the start model's drives, the candidate pool with each
candidate's first few seconds (its scan), and the held-out drives the arms are scored on.

A scan is the drive's own log cut after ``scan_s`` seconds (every message, attachment and metadata record of the
log up to that time, through the official MCAP reader and writer): exactly what the car would have recorded had it
turned back there, so ranking a candidate costs a few seconds of driving, not the whole drive.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from numpy.typing import NDArray

from perception.ingest import ingest_log
from service.ingestion import get_ingest_config
from service.settings import Settings
from sim.log import SimConfig, simulate_log

World = tuple[str, int]  # (world family or style, seed)


@dataclass(frozen=True)
class DriveSpec:
    """How the benchmark's drives are simulated (every drive alike but for its world and seed)."""

    duration_s: float
    scan_s: float
    size_m: float
    beams: int


@dataclass(frozen=True)
class Candidate:
    """One candidate drive of the pool: the whole log and its first ``scan_s`` seconds."""

    world: str
    seed: int
    drive: Path
    scan: Path

    @property
    def name(self) -> str:
        return f"{self.world}-{self.seed}"


def simulate(root: Path, world: World, spec: DriveSpec) -> Path:
    """One simulated drive (cached by world and seed under ``root``)."""
    family, seed = world
    path = root / f"{family}-{seed}.mcap"
    if not path.exists():
        config = SimConfig(
            seed=seed, world=family, duration_s=spec.duration_s, beams=spec.beams, columns=720, size_m=spec.size_m
        )
        simulate_log(path, config)
    return path


def cut_log(source: Path, out: Path, seconds: float) -> Path:
    """``source`` up to ``seconds`` after its first message: the same schemas, channels, attachments and
    metadata, the messages logged by then."""
    with source.open("rb") as src, out.open("wb") as dst:
        reader = make_reader(src)
        header = reader.get_header()
        writer = Writer(dst, compression=CompressionType.ZSTD)
        writer.start(profile=header.profile, library=header.library)
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        start: int | None = None
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            start = message.log_time if start is None else start
            if message.log_time - start > seconds * 1e9:
                break
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                schema_id = schemas.get(channel.schema_id, 0)
                channels[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schema_id, dict(channel.metadata)
                )
            writer.add_message(
                channels[channel.id], message.log_time, message.data, message.publish_time, message.sequence
            )
        for attachment in reader.iter_attachments():
            writer.add_attachment(
                attachment.create_time, attachment.log_time, attachment.name, attachment.media_type, attachment.data
            )
        for metadata in reader.iter_metadata():
            writer.add_metadata(metadata.name, dict(metadata.metadata))
        writer.finish()
    return out


def candidates(root: Path, pool: tuple[World, ...], spec: DriveSpec) -> list[Candidate]:
    """The pool's drives and their scans."""
    out: list[Candidate] = []
    for family, seed in pool:
        drive = simulate(root, (family, seed), spec)
        scan = cut_log(drive, root / f"scan-{family}-{seed}.mcap", spec.scan_s)
        out.append(Candidate(family, seed, drive, scan))
    return out


@dataclass(frozen=True)
class HeldOut:
    """The held-out states every arm is scored on: each state's past and full BEV."""

    x_past: NDArray[np.float32]
    x_full: NDArray[np.float32]
    drives: int


def held_out(root: Path, worlds: tuple[World, ...], spec: DriveSpec, settings: Settings, per_drive: int) -> HeldOut:
    """``per_drive`` evenly spaced states of each held-out drive, ingested with the arms' geometry (the drives
    never enter a buffer the arms train on)."""
    pasts: list[NDArray[np.float32]] = []
    fulls: list[NDArray[np.float32]] = []
    for world in worlds:
        with ingest_log(simulate(root, world, spec), get_ingest_config(settings)) as run:
            samples = list(run)
        if not samples:
            raise SystemExit(f"bench_where_next: held-out drive {world} gave no state; lengthen the drives")
        picks = np.unique(np.linspace(0, len(samples) - 1, min(per_drive, len(samples))).round().astype(int))
        pasts += [samples[i].x_past.astype(np.float32) for i in picks]
        fulls += [samples[i].x_full.astype(np.float32) for i in picks]
    return HeldOut(np.stack(pasts), np.stack(fulls), len(worlds))
