"""A world model's predictions along a drive, as a drive log that Foxglove and ROS tools open as they are, and live.

``predict_log`` ingests the log as ``pwm evaluate --log`` does (``service.evaluation.log_ingest_config``: the
model's geometry, the training logs' road labels), one state every ``every_m`` metres of path, samples N worlds
per state through the configured inference backend and sends each state's messages (``service.prediction_topics``;
``docs/foxglove.md`` lists the topics) to its sinks:

* an MCAP file (:class:`McapSink`, ``mcap``'s writer), written beside the target and renamed into place at the
  end, so a failed run leaves nothing behind;
* a Foxglove WebSocket server (``service.live_view``), for a Foxglove app connected while the run goes.

Both get the same bytes. Nothing is stored in the replay buffer.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel

from durable.atomic import atomic_output
from service.errors import InvalidArgumentsError
from service.live_view import LiveView
from service.prediction_topics import (
    CLOUD_TOPIC,
    EncodedMessage,
    TopicSpec,
    cloud_message,
    state_messages,
    topic_names,
    topic_specs,
)
from service.registry import WORLD_MODEL, ModelRegistry, resolve_checkpoint
from service.settings import Settings

if TYPE_CHECKING:
    from perception.ingest import IngestConfig, IngestReport
    from worldmodel.model import WorldModel

__all__ = ["LiveOptions", "McapSink", "PredictOptions", "PredictionSummary", "predict_log", "topic_names"]

METADATA_NAME = "pwm.prediction"

# (frames read, frames expected or None, states written so far)
PredictProgress = Callable[[int, int | None, int], None]


@dataclass(frozen=True)
class LiveOptions:
    """``pwm predict --live``: where the Foxglove WebSocket server listens and how the run paces itself."""

    host: str = "127.0.0.1"
    port: int = 8765
    speed: float = 1.0  # times the drive's own pace; 0: as fast as the run goes
    wait_s: float | None = None  # wait this long for a viewer before starting; None: until one comes, 0: no wait
    hold_s: float = 0.0  # keep serving this long after the drive (the last state stays on screen)


@dataclass(frozen=True)
class PredictOptions:
    """What ``pwm predict`` makes of a drive: ``model`` (a checkpoint folder, a registered version or None for the
    promoted one) samples ``n_samples`` worlds for a state every ``every_m`` metres of path, state i with seed
    ``seed + i``; ``shown_samples`` of them (at most N) get topics of their own; ``clouds`` passes every localised
    sweep through on ``/pwm/cloud``; ``live`` also publishes it all over the Foxglove WebSocket protocol."""

    model: str | Path | None = None
    n_samples: int = 8
    every_m: float = 5.0
    shown_samples: int = 3
    seed: int = 0
    clouds: bool = False
    live: LiveOptions | None = None


class PredictionSummary(BaseModel):
    """What ``pwm predict`` wrote."""

    log: str
    out: str | None
    live_url: str | None
    version: str
    backend: str
    backend_warning: str | None
    n_samples: int
    shown_samples: int
    every_m: float
    grid_size: int
    extent_m: float
    labels: str
    frames_read: int
    path_length_m: float
    ingest_status: str
    states: int
    clouds: int
    topics: dict[str, int]  # messages per topic
    bytes: int | None
    seconds: float
    states_per_s: float


class McapSink:
    """One MCAP holding every topic of a run, each registered up front with its schema (``mcap``'s writer)."""

    def __init__(self, stream: Any, specs: list[TopicSpec]) -> None:
        from mcap.writer import CompressionType, Writer

        # No profile: the file mixes protobuf (Foxglove) and CDR (ROS 2) channels, which the "ros2" profile excludes.
        self.writer = Writer(stream, compression=CompressionType.ZSTD)
        self.writer.start(profile="", library="pwm predict")
        schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        for spec in specs:
            if spec.schema_name not in schemas:
                schemas[spec.schema_name] = self.writer.register_schema(
                    spec.schema_name, spec.schema_encoding, spec.schema_data
                )
            self._channels[spec.topic] = self.writer.register_channel(
                spec.topic, spec.message_encoding, schemas[spec.schema_name]
            )

    def write(self, message: EncodedMessage) -> None:
        ns = message.log_time_ns
        self.writer.add_message(self._channels[message.topic], log_time=ns, data=message.data, publish_time=ns)

    def finish(self, metadata: dict[str, str]) -> None:
        self.writer.add_metadata(METADATA_NAME, metadata)
        self.writer.finish()


@dataclass
class _Sinks:
    """Where every message of a run goes (the MCAP and/or the live view), and how many went out per topic."""

    counts: dict[str, int]
    mcap: McapSink | None = None
    view: LiveView | None = None

    def publish(self, message: EncodedMessage) -> None:
        for sink in (self.mcap, self.view):
            if sink is not None:
                sink.write(message)
        self.counts[message.topic] += 1


def _check_arguments(log_path: Path, out: Path | None, options: PredictOptions) -> None:
    if not log_path.is_file():
        raise FileNotFoundError(f"no such log file: {log_path}")
    if out is None and options.live is None:
        raise InvalidArgumentsError("nothing to do: give --out PRED.mcap, --live, or both")
    if options.n_samples < 1:
        raise InvalidArgumentsError(f"--n must be at least 1, got {options.n_samples}")
    if not options.every_m > 0:
        raise InvalidArgumentsError(f"--every-m must be positive, got {options.every_m}")
    if options.shown_samples < 0:
        raise InvalidArgumentsError(f"--show must be 0 or more, got {options.shown_samples}")
    if out is not None and out.resolve() == log_path.resolve():
        raise InvalidArgumentsError(f"--out would overwrite the input log {log_path}")


def _ingest_config(
    settings: Settings,
    registry: ModelRegistry,
    model: WorldModel,
    model_dir: Path,
    log_path: Path,
    every_m: float,
) -> IngestConfig:
    """The log's ingestion as ``pwm evaluate --log`` does it, with one state every ``every_m`` metres."""
    from service.evaluation import log_ingest_config, training_road_labeller

    config, _ = log_ingest_config(settings, model.path or model_dir, model.grid_size)
    # No future window: a state goes out as soon as its past has been driven (one sweep later), which is when a
    # robot would predict what lies ahead, and the drive's last stretch gets states too. x_past is the same as with
    # a future window; x_full, which only evaluation needs, is not used here.
    return replace(
        config,
        future_m=0.0,
        stride_m=float(every_m),
        log_name=log_path.name,
        road_labeller=training_road_labeller(settings, registry) or config.road_labeller,
    )


def _open_sinks(
    stack: ExitStack,
    out: Path | None,
    live: LiveOptions | None,
    specs: list[TopicSpec],
    on_live: Callable[[str], None] | None,
) -> _Sinks:
    """The MCAP being written beside ``out`` and/or the live view, once a viewer came (or the wait is over)."""
    sinks = _Sinks(counts=dict.fromkeys((spec.topic for spec in specs), 0))
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        sinks.mcap = McapSink(stack.enter_context(atomic_output(out)), specs)
    if live is not None:
        sinks.view = stack.enter_context(LiveView(specs, live.host, live.port, live.speed))
        if on_live is not None:
            on_live(sinks.view.url)
        if live.wait_s != 0:
            sinks.view.wait_for_client(live.wait_s)
    return sinks


@dataclass(frozen=True)
class _Sampling:
    """How each state is sampled and shown: N worlds with seed ``seed + i`` for state i, ``shown`` with topics."""

    model: WorldModel
    n_samples: int
    shown: int
    seed: int
    clouds: bool


def _publish_predictions(
    log_path: Path,
    config: IngestConfig,
    sampling: _Sampling,
    sinks: _Sinks,
    on_progress: PredictProgress | None,
) -> tuple[int, IngestReport]:
    """Ingest the log, sample every state and publish its messages (and each sweep with ``clouds``); the number
    of states and the ingestion's report."""
    from perception.ingest import LocalisedFrame, ingest_log

    states = 0
    frames: list[int | None] = [0, None]

    def ingest_progress(done: int, total: int | None) -> None:
        frames[:] = [done, total]
        if on_progress is not None:
            on_progress(done, total, states)

    def on_frame(frame: LocalisedFrame) -> None:
        sinks.publish(cloud_message(frame))

    with ingest_log(log_path, config, ingest_progress, on_frame if sampling.clouds else None) as run:
        for sample in run:
            worlds = sampling.model.sample(sample.x_past, sampling.n_samples, seed=sampling.seed + states)
            temperature = sampling.model.road_temperature
            for message in state_messages(sample, worlds, config.grid, sampling.shown, temperature):
                sinks.publish(message)
            states += 1
            if on_progress is not None:
                on_progress(int(frames[0] or 0), frames[1], states)
    return states, run.report


def _mcap_metadata(log_path: Path, config: IngestConfig, sampling: _Sampling, every_m: float) -> dict[str, str]:
    return {
        "log": log_path.name,
        "version": sampling.model.version,
        "n_samples": str(sampling.n_samples),
        "every_m": f"{every_m:g}",
        "seed": str(sampling.seed),
        "clouds": str(sampling.clouds).lower(),
        "grid": json.dumps({"size": config.grid.size, "extent_m": config.grid.extent_m}),
    }


def predict_log(
    settings: Settings,
    log_path: str | Path,
    out_path: str | Path | None,
    options: PredictOptions,
    *,
    registry: ModelRegistry,
    on_progress: PredictProgress | None = None,
    on_live: Callable[[str], None] | None = None,
) -> PredictionSummary:
    """Run the promoted (or named) world model along ``log_path`` (read with the settings' topics); write its
    predictions to ``out_path`` and/or publish them live (``options.live``; ``on_live`` gets the server's URL once
    it listens, before the wait for a viewer).

    Raises ``FileNotFoundError`` for a missing log, :class:`InvalidArgumentsError` for bad numbers or no output at
    all, ``NoModelError`` without a model and ``LogTooShortError`` when the log yields no state (no file is left
    behind).
    """
    from service.evaluation import LogTooShortError, too_short_message
    from service.model_loading import get_inference_config
    from worldmodel.inference import load_sampler

    log_path = Path(log_path)
    out = Path(out_path) if out_path is not None else None
    _check_arguments(log_path, out, options)
    n_samples, every_m, live = options.n_samples, options.every_m, options.live
    # The model first: a bad version fails before a long ingestion, and its grid decides the states' geometry.
    model_dir, version = resolve_checkpoint(registry, WORLD_MODEL, options.model)
    model = load_sampler(model_dir, get_inference_config(settings))
    if n_samples > model.max_samples:
        raise InvalidArgumentsError(f"--n must be at most {model.max_samples} for {model.version}, got {n_samples}")
    sampling = _Sampling(model, n_samples, min(options.shown_samples, n_samples), options.seed, options.clouds)
    config = _ingest_config(settings, registry, model, model_dir, log_path, every_m)

    with ExitStack() as stack:
        sinks = _open_sinks(stack, out, live, topic_specs(sampling.shown, sampling.clouds), on_live)
        started = time.perf_counter()
        states, report = _publish_predictions(log_path, config, sampling, sinks, on_progress)
        if states == 0:
            raise LogTooShortError(too_short_message(log_path.name, report, config))
        if sinks.mcap is not None:
            sinks.mcap.finish(_mcap_metadata(log_path, config, sampling, every_m))
        seconds = time.perf_counter() - started
        if live is not None and live.hold_s > 0:
            time.sleep(live.hold_s)
    return PredictionSummary(
        log=str(log_path),
        out=str(out) if out is not None else None,
        live_url=sinks.view.url if sinks.view is not None else None,
        version=version or model.version,
        backend=model.backend,
        backend_warning=model.backend_warning,
        n_samples=n_samples,
        shown_samples=sampling.shown,
        every_m=float(every_m),
        grid_size=config.grid.size,
        extent_m=float(config.grid.extent_m),
        labels=report.labels,
        frames_read=report.frames_read,
        path_length_m=round(float(report.path_length_m), 2),
        ingest_status=report.status,
        states=states,
        clouds=sinks.counts.get(CLOUD_TOPIC, 0),
        topics=sinks.counts,
        bytes=out.stat().st_size if out is not None else None,
        seconds=round(seconds, 3),
        states_per_s=round(states / max(seconds, 1e-9), 3),
    )
