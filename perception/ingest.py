"""A drive log into BEV samples: read, clean, label, localise, accumulate by path distance, crop per sample.

``ingest_log(path, config)`` returns an ``IngestRun``: an iterator of ``BevSample`` whose ``report``
(``IngestReport``) fills in as it runs and is final once the iterator is exhausted. Steps per frame:

1. drop non-finite and absurd coordinates (counted), skip frames with too few points;
2. ego pose from the ``PoseSource`` (KISS-ICP or the log); a failure skips the frame and resets the odometry;
3. per-point classes from the labels (``LabelMap``) or, without labels, the geometric road classifier;
4. the frame's counts rasterised once in the world frame (``accumulate.frame_counts``);
5. a frame becomes a sample candidate once ``past_m`` of path lies behind it and ``stride_m`` since the previous
   candidate; it is emitted when the path has gone ``future_m`` beyond it (with ``future_m`` 0: on the next frame,
   for predictions that need no future): the sliding window sums are synced to
   its past and full windows, cropped into its ego frame, composed into states, the ego path painted as road.

Memory holds only the frames of the windows still needed (about past + future metres of path), whatever the
log's length.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from perception.accumulate import FrameCounts, WindowSum, frame_counts, world_cell_m
from perception.bev import ClassifiedPoints, compose_state, paint_path
from perception.errors import FrameError, PerceptionError
from perception.grid import Channel
from perception.ground import classify_geometric
from perception.ingest_config import IngestConfig as IngestConfig  # re-exported: ingestion's public names
from perception.ingest_report import IngestReport as IngestReport
from perception.ingest_report import refusal, skip_defects, too_short_advice
from perception.odometry import OdometryFailure, make_odometry, pose_xy_yaw
from perception.reader import (
    Frame,
    LogReader,
    open_log,
)
from perception.sample import BevSample, SampleMeta
from perception.sweeps import PathMemory

log = logging.getLogger(__name__)

ProgressCallback = Callable[[int, int | None], None]  # (frames read, frames expected or None)
# Each frame odometry placed, as used: points in the vehicle frame (deskewed when the cloud had times), and its pose
# in the odometry frame. For callers that pass clouds on (pwm predict --clouds); ingestion itself keeps none.
FrameObserver = Callable[["LocalisedFrame"], None]


@dataclass(frozen=True)
class LocalisedFrame:
    """One sweep as ingestion used it: ``points`` (N, 3) in the vehicle frame after range cleaning and deskew,
    ``intensity`` (N,) or None, ``pose`` (4x4) vehicle → odometry frame."""

    index: int
    timestamp_ns: int
    points: NDArray[np.float64]
    intensity: NDArray[np.float32] | None
    pose: NDArray[np.float64]


@dataclass
class _Kept:
    """One localised frame kept while some window may still need it."""

    index: int
    timestamp_ns: int
    pose: NDArray[np.float64]
    s: float  # path distance from the first frame (m)
    counts: FrameCounts


def open_configured_log(
    path: Path,
    config: IngestConfig,
    topic: str | None,
    *,
    odometry_topic: str | None = None,
    poses_required: bool = False,
) -> LogReader:
    """``open_log`` on ``topic`` with ``config``'s decompression and coordinate limits, vehicle frame and
    extrinsics, as ingestion reads a log (``pwm inspect`` measures the path the same way)."""
    # Inconsistent cloud messages skip their frame (counted) instead of ending the log.
    return open_log(
        path,
        topic,
        config.max_chunk_bytes,
        config.max_ratio,
        max_abs_coordinate_m=config.max_abs_coord_m,
        skip_invalid_frames=True,
        max_log_ratio=config.max_log_ratio,
        vehicle_frame=config.vehicle_frame,
        odometry_topic=odometry_topic,
        poses_required=poses_required,
        extrinsics=config.extrinsics,
    )


def ingest_log(
    path: str | Path,
    config: IngestConfig = IngestConfig(),
    on_progress: ProgressCallback | None = None,
    on_frame: FrameObserver | None = None,
) -> IngestRun:
    """Open ``path`` (raising the reader's typed errors at once) and return the sample iterator; ``on_frame`` sees
    every frame odometry placed, before the samples that frame completes."""
    return IngestRun(Path(path), config, on_progress, on_frame)


class IngestRun(Iterator[BevSample]):
    """Iterator of samples of one log; ``report`` is final once exhausted. Use as a context manager or
    exhaust it so the file is closed."""

    def __init__(
        self,
        path: Path,
        config: IngestConfig,
        on_progress: ProgressCallback | None,
        on_frame: FrameObserver | None = None,
    ) -> None:
        self.config = config
        self._on_progress = on_progress
        self._on_frame = on_frame
        self._reader: LogReader = open_configured_log(
            path, config, config.topic, odometry_topic=config.pose_topic, poses_required=config.odometry == "log"
        )
        self.report = IngestReport(
            log_name=config.log_name or path.name, topic=self._reader.topic, odometry=config.odometry
        )
        self._samples = self._run()

    def __iter__(self) -> IngestRun:
        return self

    def __next__(self) -> BevSample:
        return next(self._samples)

    def __enter__(self) -> IngestRun:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._samples.close()
        self._reader.close()

    @property
    def expected_frames(self) -> int | None:
        return self._reader.expected_frames

    # -- the pipeline -------------------------------------------------------------------------------------------
    def _run(self) -> Generator[BevSample, None, None]:
        cfg, report = self.config, self.report
        odometry = make_odometry(
            cfg.odometry, cfg.max_range_m, cfg.min_range_m, cfg.voxel_size_m, cfg.deskew, cfg.icp_threads
        )
        cell_m = world_cell_m(cfg.grid)
        kept: dict[int, _Kept] = {}
        order: deque[int] = deque()  # kept keys, oldest first
        candidates: deque[int] = deque()
        past_win, full_win = WindowSum(cell_m), WindowSum(cell_m)
        past_span = min(cfg.past_m, cfg.memory_m)
        s_total, last_candidate_s = 0.0, -np.inf
        last_pose: NDArray[np.float64] | None = None
        path = PathMemory()  # the recent path, for the learned labeller's distance-to-path feature
        gt = _GroundTruthPath()
        seq = 0
        frame_error: str | None = None  # clouds that cannot be put in the vehicle frame: the refusal's reason
        started = time.perf_counter()
        expected = self._reader.expected_frames

        def emit(p: int) -> BevSample | None:
            return self._sample(p, kept, order, past_win, full_win, past_span)

        try:
            for frame in self._reader:
                report.frames_read += 1
                report.drop_points("invalid_coordinates", frame.dropped_points)
                if self._on_progress is not None:
                    self._on_progress(report.frames_read, expected)
                gt.add(frame.gt_pose)
                cleaned = self._clean(frame)
                if len(cleaned.points) < cfg.min_points:
                    report.skip("too_few_points")
                    continue
                try:
                    pose = odometry.pose(cleaned)
                except OdometryFailure as exc:
                    log.warning("%s: %s", report.log_name, exc)
                    report.skip("odometry_failed" if cfg.odometry == "kiss-icp" else "no_pose")
                    odometry.reset()
                    continue
                step = 0.0 if last_pose is None else float(np.hypot(*(pose[:2, 3] - last_pose[:2, 3])))
                if last_pose is not None and step < cfg.min_step_m:
                    report.skip("stationary")
                    continue
                if cleaned.point_times is not None:
                    # Deskewed points go with KISS-ICP's end-of-sweep pose; without times they are the same.
                    cleaned = replace(cleaned, points=odometry.compensated(cleaned))
                if self._on_frame is not None:
                    self._on_frame(
                        LocalisedFrame(frame.index, frame.timestamp_ns, cleaned.points, cleaned.intensity, pose)
                    )
                path.add(pose)
                classes, ground = self._classify(cleaned, path.in_frame(pose))
                world = cleaned.points @ pose[:3, :3].T + pose[:3, 3]
                counts = frame_counts(ClassifiedPoints(world, classes, ground, cleaned.intensity), cell_m)
                s_total += step
                last_pose = pose
                kept[seq] = _Kept(frame.index, frame.timestamp_ns, pose, s_total, counts)
                order.append(seq)
                report.frames_used += 1
                # Candidates whose future is complete (this frame lies beyond it) are emitted now.
                while candidates and s_total > kept[candidates[0]].s + cfg.future_m:
                    sample = emit(candidates.popleft())
                    if sample is not None:
                        yield sample
                if s_total >= past_span and s_total - last_candidate_s >= cfg.stride_m:
                    candidates.append(seq)
                    last_candidate_s = s_total
                self._forget(kept, order, candidates, seq, past_span, past_win, full_win)
                if len(kept) > report.peak_kept_frames:
                    report.peak_kept_frames = len(kept)
                    report.peak_kept_bytes = max(report.peak_kept_bytes, sum(k.counts.nbytes for k in kept.values()))
                seq += 1
        except FrameError as exc:
            # The log's tf does not place the clouds: a defect of the log, refused (with this reason, no warning
            # on top) when no frame was used yet, else partial.
            if report.frames_used:
                log.warning("%s: stopped at frame %d: %s", report.log_name, report.frames_read, exc)
            report.status, report.error, frame_error = "partial", str(exc), str(exc)
        except PerceptionError as exc:
            # A log that breaks off mid-way keeps what was read; one that yields nothing is an error.
            if report.frames_read == 0:
                raise
            log.warning("%s: stopped at frame %d: %s", report.log_name, report.frames_read, exc)
            report.status, report.error = "partial", str(exc)
        finally:
            self._reader.close()
        while candidates and s_total >= kept[candidates[0]].s + cfg.future_m:
            sample = emit(candidates.popleft())
            if sample is not None:
                yield sample
        report.odometry_resets = odometry.resets
        report.gt_path_length_m = gt.length_m
        self._finish(s_total, frame_error)
        report.seconds = time.perf_counter() - started
        report.frames_per_s = report.frames_read / report.seconds if report.seconds > 0 else 0.0

    def _finish(self, s_total: float, frame_error: str | None) -> None:
        """The report's final counts and status once the log is read: partial, too short or refused, and why."""
        cfg, report = self.config, self.report
        for reason, n in self._reader.frames_skipped.items():
            report.skip(reason, n)
            report.frames_read += n
        report.path_length_m = s_total
        if self._reader.status == "partial" and report.status == "ok":
            report.status, report.error = "partial", self._reader.error
        report.min_path_m = cfg.min_path_m
        if report.frames_used == 0:
            # Nothing in the log could be used: refuse it with the reasons instead of "ok, 0 samples".
            report.status = "refused"
            report.error = frame_error or refusal(report, self._reader.skip_details, report.error)
        elif report.status == "ok" and s_total < cfg.min_path_m:
            # Not an error of the log, but it taught nothing: say why instead of a silent "ok, 0 samples".
            report.status = "too_short"
            report.error = too_short_advice(s_total, cfg)
        defects = skip_defects(report.frames_skipped)
        if defects and report.status == "ok":
            report.status, report.error = "partial", f"frames skipped: {defects}"

    def _clean(self, frame: Frame) -> Frame:
        """Keep points within the range band. The reader already dropped NaN / inf / absurd coordinates; a NaN
        that slipped through fails both range comparisons, so it goes too (counted as non-finite)."""
        points = frame.points
        r2 = np.einsum("ij,ij->i", points, points)
        keep = (r2 >= self.config.min_range_m**2) & (r2 <= self.config.max_range_m**2)
        if keep.all():
            return frame
        self.report.drop_points("non_finite", int(np.count_nonzero(np.isnan(r2))))
        intensity = frame.intensity[keep] if frame.intensity is not None else None
        if intensity is not None and not np.all(np.isfinite(intensity)):
            intensity = np.nan_to_num(intensity, nan=0.0, posinf=0.0, neginf=0.0)
        return replace(
            frame,
            points=points[keep],
            intensity=intensity,
            labels=frame.labels[keep] if frame.labels is not None else None,
            point_times=frame.point_times[keep] if frame.point_times is not None else None,
        )

    def _classify(self, frame: Frame, path_xy: NDArray[np.float64]) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
        """Log labels when the cloud has them, else the learned labeller when one is configured, else geometry.
        The report names the source (and the labeller's version), so every sample records what labelled it."""
        if frame.labels is not None and self.config.use_log_labels:
            self.report.labels = "labels"
            return self.config.label_map.classify(frame.labels)
        labeller = self.config.road_labeller
        if labeller is not None:
            self.report.labels, self.report.labeller_version = "learned", labeller.version
            return labeller.classify(frame.points, frame.intensity, path_xy)
        return classify_geometric(frame.points, frame.intensity, self.config.ground_rules)

    def _forget(
        self,
        kept: dict[int, _Kept],
        order: deque[int],
        candidates: deque[int],
        newest: int,
        past_span: float,
        past_win: WindowSum,
        full_win: WindowSum,
    ) -> None:
        """Drop frames no pending or future sample can reach (before the oldest candidate's past window)."""
        anchor = kept[candidates[0]].s if candidates else kept[newest].s
        while order and kept[order[0]].s < anchor - past_span:
            key = order.popleft()
            for window in (past_win, full_win):
                if key in window.members:
                    window.add(key, kept[key].counts, -1.0)
            del kept[key]

    def _sample(
        self,
        p: int,
        kept: dict[int, _Kept],
        order: deque[int],
        past_win: WindowSum,
        full_win: WindowSum,
        past_span: float,
    ) -> BevSample | None:
        cfg, report = self.config, self.report
        present = kept[p]
        if present.index in cfg.skip_sample_frames:
            report.samples_existing += 1
            return None
        lo, hi = present.s - past_span, present.s + cfg.future_m
        full_keys = [q for q in order if lo <= kept[q].s <= hi]
        past_keys = [q for q in full_keys if q <= p]
        past_win.sync(past_keys, {q: kept[q].counts for q in past_keys + list(past_win.members)})
        full_win.sync(full_keys, {q: kept[q].counts for q in full_keys + list(full_win.members)})
        xyyaw = pose_xy_yaw(present.pose)
        ego_z = float(present.pose[2, 3])
        x_past = compose_state(past_win.crop(xyyaw, ego_z, cfg.grid), cfg.bev)
        if float(np.mean(x_past[Channel.OBSERVED] > 0.5)) < cfg.min_observed_fraction:
            report.samples_dropped_sparse += 1
            return None
        x_full = compose_state(full_win.crop(xyyaw, ego_z, cfg.grid), cfg.bev)
        trajectory = _ego_trajectory([kept[q].pose for q in full_keys], present.pose)
        n_past = len(past_keys)
        paint_path(x_past, trajectory[:n_past, :2].astype(np.float64), cfg.grid, cfg.bev.path_width_cells)
        paint_path(x_full, trajectory[:, :2].astype(np.float64), cfg.grid, cfg.bev.path_width_cells)
        report.samples += 1
        meta = SampleMeta(
            log_name=report.log_name,
            frame_index=present.index,
            timestamp_ns=present.timestamp_ns,
            pose_xy_yaw=xyyaw,
            labels_source=report.labels,
            labeller_version=report.labeller_version,
            odometry=cfg.odometry,
        )
        extras = {"past_frames": float(n_past), "full_frames": float(len(full_keys)), "path_s_m": present.s}
        return BevSample(x_past=x_past, x_full=x_full, trajectory=trajectory, meta=meta, extras=extras)


class _GroundTruthPath:
    """The length of the log's own pose track over the frames read; None once a frame had no pose."""

    def __init__(self) -> None:
        self._length, self._complete = 0.0, True
        self._last: NDArray[np.float64] | None = None

    def add(self, pose: NDArray[np.float64] | None) -> None:
        if pose is None:
            self._complete = False
            return
        if self._last is not None:
            self._length += float(np.hypot(*(pose[:2, 3] - self._last[:2, 3])))
        self._last = pose

    @property
    def length_m(self) -> float | None:
        return self._length if self._complete and self._last is not None else None


def _ego_trajectory(poses: list[NDArray[np.float64]], present: NDArray[np.float64]) -> NDArray[np.float32]:
    """(T, 3) x, y, yaw of ``poses`` in the ego frame of ``present``."""
    inverse = np.linalg.inv(present)
    out = np.zeros((len(poses), 3), dtype=np.float32)
    for i, pose in enumerate(poses):
        rel = inverse @ pose
        out[i] = (rel[0, 3], rel[1, 3], np.arctan2(rel[1, 0], rel[0, 0]))
    return out
