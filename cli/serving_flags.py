"""The flags ``pwm serve`` and ``pwm run`` share for the API's address and its protection, and the one way they
become settings, so both commands bind, protect and refuse an open bind alike."""

from __future__ import annotations

import argparse

from cli.arguments import given, port
from service.settings import Settings


def add_serving_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", help="interface to bind (PWM_API__HOST, default 127.0.0.1)")
    parser.add_argument("--port", type=port, help="TCP port (PWM_API__PORT, default 8000; 0 picks a free one)")
    parser.add_argument("--api-key", help="require this key on mutating calls (PWM_API_KEY)")
    parser.add_argument(
        "--allow-open",
        action="store_true",
        default=None,
        help="serve on a non-loopback address without an API key (PWM_API__ALLOW_OPEN); without it such a "
        "start is refused",
    )


def with_serving_flags(args: argparse.Namespace, settings: Settings) -> Settings:
    """``settings`` with the flags given on the command line in its ``api`` section (flags left out keep it)."""
    updates = given(host=args.host, port=args.port, api_key=args.api_key, allow_open=args.allow_open)
    if not updates:
        return settings
    return settings.model_copy(update={"api": settings.api.model_copy(update=updates)})
