"""What an ingestion did: ``IngestReport``, and the reasons it gives when a log is partial, too short or refused."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from perception.ingest_config import IngestConfig
from perception.odometry import OdometryName


class IngestReport(BaseModel):
    """What an ingestion did. ``status`` is ``partial`` when the log was truncated or broke off mid-way or some
    frames were skipped for a defect (``frames_skipped`` counts them per reason; a standing car's frames are not a
    defect), ``too_short`` when its path never covered one sample's past + future (``min_path_m``), and
    ``refused`` when not one frame was usable (no valid point cloud). ``error`` says why whenever it is not ok."""

    log_name: str
    topic: str | None = None
    frames_read: int = 0
    frames_used: int = 0
    frames_skipped: dict[str, int] = Field(default_factory=dict)
    points_dropped: dict[str, int] = Field(default_factory=dict)
    samples: int = 0
    samples_existing: int = 0  # candidates skipped because their frame was already stored
    samples_dropped_sparse: int = 0  # under min_observed_fraction observed in x_past
    path_length_m: float = 0.0
    min_path_m: float = 0.0  # the path one sample needs (past + future windows)
    gt_path_length_m: float | None = None
    odometry: OdometryName = "kiss-icp"
    odometry_resets: int = 0
    peak_kept_frames: int = 0  # frames held for the windows at once: bounded by path length, not log length
    peak_kept_bytes: int = 0
    labels: Literal["labels", "learned", "geometric"] = "geometric"
    labeller_version: str | None = None  # the learned labeller's version when labels == "learned"
    seconds: float = 0.0
    frames_per_s: float = 0.0
    status: Literal["ok", "partial", "too_short", "refused"] = "ok"
    error: str | None = None

    def skip(self, reason: str, n: int = 1) -> None:
        self.frames_skipped[reason] = self.frames_skipped.get(reason, 0) + n

    def drop_points(self, reason: str, n: int) -> None:
        if n:
            self.points_dropped[reason] = self.points_dropped.get(reason, 0) + n


def too_short_advice(path_m: float, config: IngestConfig) -> str:
    """Why a drive of ``path_m`` metres makes no sample with ``config``'s windows, and what to do about it."""
    past = min(config.past_m, config.memory_m)
    return (
        f"the drive's path ({path_m:.1f} m) is shorter than one sample needs ({config.min_path_m:g} m: past "
        f"{past:g} m + future {config.future_m:g} m); {longer_drive_advice(config)}"
    )


def longer_drive_advice(config: IngestConfig) -> str:
    """What to do about a drive too short for ``config``'s windows (``pwm inspect`` says it before ingestion)."""
    return (
        f"record a drive of at least {config.min_path_m:g} m, or use shorter windows (--past-m / --future-m, "
        "settings perception.past_m / perception.future_m; a model trained on other windows will not take these "
        "states)"
    )


# Skip reasons that are no defect of the log: a standing car's frames add nothing, by design.
_BENIGN_SKIPS = frozenset({"stationary"})


def skip_defects(skipped: dict[str, int]) -> str:
    """The skip counts that make a log partial, as ``reason n, ...`` (empty when none)."""
    return ", ".join(f"{reason} {n}" for reason, n in sorted(skipped.items()) if reason not in _BENIGN_SKIPS and n)


def refusal(report: IngestReport, details: dict[str, str], error: str | None) -> str:
    """Why a log without one usable frame is refused: the skip counts and the last detail of each reason."""
    if report.frames_read == 0:
        reason = f"no point cloud on {report.topic or 'the cloud topic'}"
    else:
        counts = ", ".join(f"{r} {n}" for r, n in sorted(report.frames_skipped.items())) or "none usable"
        reason = f"no valid point cloud in {report.frames_read} frames (skipped: {counts})"
        shown = [f"{r}: {d}" for r, d in sorted(details.items())]
        if shown:
            reason += "; last " + "; ".join(shown)
    return reason + (f"; {error}" if error else "")
