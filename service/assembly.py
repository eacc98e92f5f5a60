"""What a process builds on top of its runtime: the worker with every job handler and the continual-learning
policy, the API's dynamic-batching sampler and its upload intake.

``service.runtime`` opens things; this module only wires what it opened into the objects a process runs, so the
handlers, the scheduler and the serving code can take a :class:`~service.runtime.Runtime` as an argument without an
import cycle back to the module that builds them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

from service.runtime import Runtime, open_runtime
from service.settings import Settings

if TYPE_CHECKING:  # lazy at run time: keeps `pwm --help` from importing the whole stack
    from service.serving import SamplingService
    from service.uploads import LogIntake
    from service.worker import Worker


def build_sampling_service(runtime: Runtime) -> SamplingService:
    """The API's dynamic-batching sampler over the runtime's registry."""
    from service.model_loading import backend_loader, get_inference_config
    from service.serving import SamplingService, ServingConfig

    settings = runtime.settings
    loader = backend_loader(get_inference_config(settings, num_threads=settings.threads.api))
    return SamplingService(runtime.registry, loader, ServingConfig.from_settings(settings))


def build_log_intake(runtime: Runtime) -> LogIntake | None:
    """Where uploaded logs go (stored, registered in the buffer, queued); None without a buffer."""
    from service.uploads import LogIntake, UploadStore

    if runtime.replay is None:
        return None
    settings = runtime.settings
    store = UploadStore(
        settings.upload_dir,
        settings.api.max_upload_bytes,
        max_chunk_bytes=settings.perception.max_chunk_bytes,
        max_compression_ratio=settings.perception.max_ratio,
        max_log_ratio=settings.perception.max_log_ratio,
        objects=runtime.uploads,
    )
    return LogIntake(store, runtime.replay, runtime.queue, runtime.factory)


def build_worker(
    settings: Settings, name: str | None = None, kinds: Sequence[str] | None = None, policy: bool = True
) -> tuple[Worker, Runtime]:
    """A worker with every job handler and (optionally) the continual-learning policy, over a fresh runtime that
    the caller closes."""
    from service.base_models import register_base_models
    from service.handlers import build_handlers
    from service.road_labeller import LabellerTrigger
    from service.scheduler import ContinualPolicy
    from service.threads import limit_torch_threads
    from service.worker import Worker

    runtime = open_runtime(settings)
    try:
        limit_torch_threads(settings.threads.worker)
        register_base_models(settings, runtime.registry)
        continual = ContinualPolicy(runtime.factory, runtime.queue, settings.scheduler)
        labeller = LabellerTrigger(runtime.buffer, runtime.registry, runtime.queue, settings, uploads=runtime.uploads)

        def tick() -> None:
            continual.tick()
            # The road labeller trains on labelled logs and re-labels after a promotion, as the data calls for it.
            labeller.tick()

        worker = Worker(
            settings, runtime.queue, build_handlers(runtime), name=name, kinds=kinds, policy=tick if policy else None
        )
    except BaseException:
        runtime.close()
        raise
    return worker, runtime
