"""``pwm worker``: claim and run background jobs (ingest, pseudo-GT, fine-tune, evaluate) from the shared queue."""

from __future__ import annotations

import argparse
import logging
import sys

from cli.arguments import add_json, non_negative
from cli.output import emit
from service.jobs import JOB_KINDS
from service.settings import Settings

log = logging.getLogger(__name__)


def _kinds(text: str) -> list[str]:
    kinds = [k.strip() for k in text.split(",") if k.strip()]
    unknown = [k for k in kinds if k not in JOB_KINDS]
    if unknown or not kinds:
        raise argparse.ArgumentTypeError(
            f"unknown job kind(s) {', '.join(unknown) or '(none)'}; known: {', '.join(JOB_KINDS)}"
        )
    return kinds


HELP = "run background jobs from the queue and the continual-learning policy"
DESCRIPTION = (
    "Claims jobs from the database queue under a lease renewed by heartbeats, so several workers can share "
    "one PostgreSQL queue and a killed worker's job is taken over and resumed. Between jobs it runs the "
    "continual-learning policy (settings section 'scheduler'). Stops cleanly on SIGINT/SIGTERM. While alive it "
    "touches a heartbeat file (scheduler.worker_heartbeat_file); `pwm worker --check` reads it, as the "
    "container health check."
)


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--name", help="worker name shown in the jobs table (default host:pid)")
    parser.add_argument(
        "--kinds",
        type=_kinds,
        default=list(JOB_KINDS),
        help=f"comma-separated job kinds to take (default all: {','.join(JOB_KINDS)})",
    )
    parser.add_argument("--no-policy", action="store_true", help="only run queued jobs; never start training rounds")
    parser.add_argument("--until-idle", action="store_true", help="exit once the queue is empty (batch use, tests)")
    parser.add_argument("--max-jobs", type=int, default=None, help="exit after this many jobs")
    parser.add_argument(
        "--check",
        action="store_true",
        help="do no work: exit 0 when this host's worker heartbeat is fresh, 1 with the reason when it is stale "
        "or missing (a health check; opens no database)",
    )
    parser.add_argument(
        "--max-age",
        type=non_negative("a number of seconds"),
        default=None,
        help="with --check: the oldest heartbeat that counts as alive (default scheduler.lease_s, the silence "
        "after which the worker's job would be taken from it anyway)",
    )
    add_json(parser, "the summary on exit")
    parser.set_defaults(handler=run)


def check(args: argparse.Namespace, settings: Settings) -> int:
    from service.heartbeat import check_heartbeat

    max_age = args.max_age if args.max_age is not None else settings.scheduler.lease_s
    status = check_heartbeat(settings.worker_heartbeat_file, max_age)
    if args.json:
        emit({"fresh": status.fresh, "age_s": status.age_s, "reason": status.reason}, True, status.reason)
    else:
        print(status.reason, file=sys.stdout if status.fresh else sys.stderr)
    return 0 if status.fresh else 1


def run(args: argparse.Namespace, settings: Settings) -> int:
    if args.check:
        return check(args, settings)
    from service.assembly import build_worker
    from service.embedded import stop_on_signals
    from service.threads import lower_process_priority

    lower_process_priority(settings.threads.worker_niceness)  # before any thread starts: they inherit it
    worker, runtime = build_worker(settings, name=args.name, kinds=args.kinds, policy=not args.no_policy)
    stop = stop_on_signals()
    try:
        done = worker.run(stop=stop, max_jobs=args.max_jobs, until_idle=args.until_idle)
    finally:
        runtime.close()
    emit({"worker": worker.name, "jobs": done}, args.json, f"worker {worker.name} ran {done} job(s)")
    return 0
