"""``pwm serve``: the REST API under uvicorn (one worker: the sampler batches requests inside the process)."""

from __future__ import annotations

import argparse
import sys

from cli.arguments import given, port
from service.settings import Settings

HELP = "serve the REST API (sampling, uploads, statistics, health)"
DESCRIPTION = (
    "Run the FastAPI app under uvicorn. It loads the promoted world model, swaps in newly promoted "
    "versions, and answers POST /v1/sample; /docs shows the API. Training and ingestion run in "
    "`pwm worker`."
)


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", help="interface to bind (PWM_API__HOST, default 127.0.0.1)")
    parser.add_argument("--port", type=port, help="TCP port (PWM_API__PORT, default 8000; 0 picks a free one)")
    parser.add_argument("--api-key", help="require this key on mutating calls (PWM_API_KEY)")
    parser.add_argument("--access-log", action="store_true", help="log every request")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    import uvicorn
    from uvicorn.config import STARTUP_FAILURE

    from api.app import create_app
    from service.http_server import server_config

    updates = given(host=args.host, port=args.port, api_key=args.api_key)
    if updates:
        settings = settings.model_copy(update={"api": settings.api.model_copy(update=updates)})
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
