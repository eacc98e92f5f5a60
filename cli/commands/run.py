"""``pwm run``: the embedded default — API, worker and continual learning in one process tree."""

from __future__ import annotations

import argparse

from cli.serving_flags import add_serving_flags, with_serving_flags
from service.settings import Settings

HELP = "run the whole service on the embedded defaults (SQLite and ./var)"
DESCRIPTION = (
    "Serves the API and runs a worker child process. On an empty buffer it first simulates a few drive "
    "logs (settings scheduler.bootstrap_logs / bootstrap_duration_s) and queues them for ingestion; the "
    "worker ingests them, trains stage 1 and the world model, and promotes the first model, which the "
    "server picks up without a restart. Afterwards every uploaded log feeds the same loop. A non-loopback "
    "--host needs an API key or --allow-open."
)


def register(parser: argparse.ArgumentParser) -> None:
    add_serving_flags(parser)
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    from api.app import create_app
    from service.embedded import run_embedded

    return run_embedded(with_serving_flags(args, settings), create_app)
