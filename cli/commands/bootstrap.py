"""``pwm bootstrap``: the simulated drives ``pwm run`` makes on an empty buffer, for a deployment whose API and
workers run as separate processes (the compose stack's one-shot ``bootstrap`` service)."""

from __future__ import annotations

import argparse

from cli.arguments import add_json
from cli.output import emit
from service.settings import Settings

HELP = "on an empty buffer, simulate the bootstrap drives and queue them for the workers"
DESCRIPTION = (
    "Does what `pwm run` does before its first round: when the buffer holds no log, simulates "
    "scheduler.bootstrap_logs drives of scheduler.bootstrap_duration_s seconds, stores them like uploads and "
    "queues their ingestion (one of them in the validation split), then exits; a `pwm worker` ingests and "
    "trains on them. On a buffer that holds any log it does nothing, so it is safe to run on every start."
)


def register(parser: argparse.ArgumentParser) -> None:
    add_json(parser, "the new log ids")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    from service.embedded import bootstrap_logs
    from service.runtime import open_runtime

    # Absolute, as pwm run makes it: the queued jobs name the stored files, and a worker may run elsewhere.
    settings = settings.model_copy(update={"data_dir": settings.data_dir.resolve()})
    with open_runtime(settings) as runtime:
        ids = bootstrap_logs(runtime)
    line = f"bootstrap: {len(ids)} simulated log(s) queued for ingestion" if ids else "bootstrap: the buffer has logs"
    emit({"queued_logs": ids}, args.json, line)
    return 0
