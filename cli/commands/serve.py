"""``pwm serve``: the REST API under uvicorn (one worker: the sampler batches requests inside the process)."""

from __future__ import annotations

import argparse
import sys

from cli.serving_flags import add_serving_flags, with_serving_flags
from service.settings import Settings

HELP = "serve the REST API (sampling, uploads, statistics, health)"
DESCRIPTION = (
    "Run the FastAPI app under uvicorn. It loads the promoted world model (on an empty registry the shipped "
    "base models are registered first, so it answers at once), swaps in newly promoted versions, and answers "
    "POST /v1/sample; /docs shows the API. Training and ingestion run in `pwm worker`. A non-loopback --host "
    "needs an API key or --allow-open."
)


def register(parser: argparse.ArgumentParser) -> None:
    add_serving_flags(parser)
    parser.add_argument("--access-log", action="store_true", help="log every request")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    import uvicorn
    from uvicorn.config import STARTUP_FAILURE

    from api.app import create_app
    from service.base_models import register_base_models
    from service.http_server import check_bind, server_config
    from service.runtime import open_runtime

    settings = with_serving_flags(args, settings)
    check_bind(settings)  # before anything is opened: a refused start changes nothing
    with open_runtime(settings, with_buffer=False) as runtime:  # migrates, as pwm run does before serving
        # On an empty registry the API then answers with the shipped base model from its first request, even
        # before any worker has started (a fresh compose stack).
        register_base_models(settings, runtime.registry)
    # The sampler thread runs Python-heavy forward passes; a shorter GIL switch interval (default 5 ms) lets the
    # event loop answer probes and small calls promptly while sampling keeps every core busy.
    sys.setswitchinterval(0.001)
    server = uvicorn.Server(server_config(create_app(settings), settings, access_log=args.access_log))
    try:
        server.run()
    except KeyboardInterrupt:  # uvicorn re-raises the Ctrl-C it has already shut down on: a clean stop
        pass
    # uvicorn exits by itself when binding or startup fails; stopped before it started is a failure, as in uvicorn.run.
    return 0 if server.started else STARTUP_FAILURE
