"""``pwm ingest LOG.mcap|BAG``: a drive log (or a ROS bag, converted once) into BEV samples, stored in the replay
buffer or as .npz files."""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from cli.arguments import add_json, positive_metres
from cli.drive_inputs import add_drive_log, add_topic_flags, drive_log_arg, with_topic_flags
from cli.output import emit, progress_to
from perception.grid import SUPPORTED_SIZES, GridSpec
from perception.ingest import IngestConfig, IngestReport, ingest_log
from perception.road_features import RoadLabeller
from perception.sample import BevSample
from service.ingestion import get_ingest_config, ingest_into_buffer
from service.settings import Settings

HELP = "turn an MCAP drive log or a ROS bag into partial BEV world states"
DESCRIPTION = (
    "Read the log's point clouds (sensor_msgs/msg/PointCloud2 or foxglove.PointCloud), localise each frame "
    "(KISS-ICP or the log's poses), accumulate frames by path distance and write one sample per stride: "
    "into the replay buffer of the settings, or as .npz files into --out-dir. Re-running on the same log "
    "skips the samples the buffer already holds. A ROS 1 .bag file or a ROS 2 bag folder is first converted "
    "into <data-dir>/converted/ (as `pwm convert` does; once per bag content, kept for re-reading). "
    "Defaults come from the perception settings."
)


def register(parser: argparse.ArgumentParser) -> None:
    add_drive_log(parser)
    add_topic_flags(parser)
    parser.add_argument("--grid", type=int, choices=SUPPORTED_SIZES, help="BEV cells per side")
    parser.add_argument("--past-m", type=positive_metres, help="path length of past frames per sample (m)")
    parser.add_argument("--future-m", type=positive_metres, help="path length of future frames per sample (m)")
    parser.add_argument("--stride-m", type=positive_metres, help="minimum path between samples (m)")
    parser.add_argument(
        "--memory-m", type=positive_metres, help="cap on the past window (m of path; past spans min(past, memory))"
    )
    parser.add_argument("--poses", choices=("kiss-icp", "log"), help="odometry source")
    parser.add_argument("--out-dir", type=Path, metavar="DIR", help="write .npz samples here instead of the buffer")
    parser.add_argument("--no-skip-existing", action="store_true", help="recompose samples the buffer holds")
    add_json(parser, "the report")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    settings = with_topic_flags(args, settings)
    grid = GridSpec(args.grid, settings.perception.extent_m) if args.grid else None
    config = get_ingest_config(
        settings,
        grid=grid,
        past_m=args.past_m,
        future_m=args.future_m,
        stride_m=args.stride_m,
        memory_m=args.memory_m,
        odometry=args.poses,
        topic=args.topic,
    )
    log = drive_log_arg(args.log, settings)
    with progress_to("ingest", unit="frame") as on_progress:
        if args.out_dir is not None:
            report = _ingest_to_folder(log, args.out_dir, config, on_progress, lambda: _promoted_labeller(settings))
            where = str(args.out_dir)
        else:
            from service.road_labeller import promoted_labeller
            from service.runtime import open_runtime  # lazy: opening runs migrations

            with open_runtime(settings) as rt:
                labeller = promoted_labeller(rt.registry, settings)
                report = ingest_into_buffer(
                    log,
                    rt.buffer,
                    settings,
                    on_progress=on_progress,
                    skip_existing=not args.no_skip_existing,
                    config=config,
                    road_labeller=labeller,
                )
            where = "replay buffer"
    labels = report.labels + (f" {report.labeller_version}" if report.labeller_version else "")
    skipped = ", ".join(f"{k} {v}" for k, v in sorted(report.frames_skipped.items())) or "none"
    line = (
        f"{report.log_name}: {report.status}, {report.samples} samples to {where} from {report.frames_read} frames "
        f"(skipped: {skipped}), path {report.path_length_m:.1f} m, odometry {report.odometry}, labels "
        f"{labels}, {report.seconds:.1f} s ({report.frames_per_s:.1f} frames/s)"
        + (f"; {report.error}" if report.error else "")
    )
    if report.status == "refused":
        # Nothing usable: a user error of the input, so one line on stderr and exit code 2 (the JSON report still
        # goes to stdout for scripts).
        if args.json:
            emit(report, True, line)
        print(f"pwm ingest: error: {report.log_name} refused: {report.error}", file=sys.stderr)
        return 2
    emit(report, args.json, line)
    if report.status == "too_short":
        # Stored as too_short and not an input error (exit 0), but nothing was learnt: say so where a person looks.
        print(f"pwm ingest: warning: {report.log_name} made no sample: {report.error}", file=sys.stderr)
    return 0


def _ingest_to_folder(
    log: Path,
    out_dir: Path,
    config: IngestConfig,
    on_progress: Callable[[int, int | None], None],
    labeller: Callable[[], RoadLabeller | None],
) -> IngestReport:
    with ingest_log(log, config):  # a bad log fails here, before the database or the folder is touched
        pass
    # Labelled as the buffer's samples would be: the promoted learned labeller, else the geometric classifier.
    run = ingest_log(log, replace(config, road_labeller=labeller() or config.road_labeller), on_progress=on_progress)
    out_dir.mkdir(parents=True, exist_ok=True)
    with run:
        for sample in run:
            save_sample(out_dir / f"{log.stem}_{sample.meta.frame_index:06d}.npz", sample)
    return run.report


def _promoted_labeller(settings: Settings) -> RoadLabeller | None:
    """The registry's promoted labeller, for samples written to a folder. An embedded database that does not exist
    yet has none, and is not created for it: ``--out-dir`` alone leaves the data folder as it was."""
    from sqlalchemy.engine import make_url

    from service.road_labeller import promoted_labeller
    from service.runtime import open_runtime  # lazy: opening runs migrations

    url = make_url(settings.resolved_database_url)
    if url.get_backend_name() == "sqlite" and not (url.database and Path(url.database).is_file()):
        return None
    with open_runtime(settings, with_buffer=False) as rt:
        return promoted_labeller(rt.registry, settings)


def save_sample(path: Path, sample: BevSample) -> Path:
    """One sample as .npz (x_past, x_full, trajectory, meta as JSON), written to a temporary name then renamed so
    a killed run leaves no half-written file."""
    tmp = path.with_name(path.name + ".tmp")
    meta = json.dumps({**sample.meta.__dict__, "extras": sample.extras})
    with tmp.open("wb") as stream:
        np.savez_compressed(
            stream, x_past=sample.x_past, x_full=sample.x_full, trajectory=sample.trajectory, meta=np.array(meta)
        )
    os.replace(tmp, path)
    return path
