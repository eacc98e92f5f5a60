"""A worker process for the lease tests: the real Worker and JobQueue, with a workload that takes a few seconds and
reports progress as it goes (each step appends to a trace file, so the test can tell which worker did what)."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

from replay.db import make_engine, session_factory
from service.jobs import JobQueue
from service.settings import load_settings
from service.worker import JobContext, Worker


def main(url: str, trace: str, name: str, steps: int, lease_s: float, heartbeat_s: float) -> None:
    settings = load_settings(data_dir=Path(trace).parent, scheduler={"lease_s": lease_s, "heartbeat_s": heartbeat_s})
    queue = JobQueue(session_factory(make_engine(url)))

    def slow(ctx: JobContext) -> dict[str, Any]:
        for step in range(steps):
            time.sleep(0.1)
            ctx.report(step=step)
            with open(trace, "a") as fh:
                fh.write(f"{name} {ctx.job.id} {step}\n")
        return {"by": name}

    Worker(settings, queue, {"fine-tune": slow}, name=name, policy=None).run(until_idle=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), float(sys.argv[5]), float(sys.argv[6]))
