"""Faults while it works (issue 31): the service as deployed, under steady load, with faults injected on a schedule.

The stack: ``pwm serve`` and two ``pwm worker`` processes (continual policy) on a private PostgreSQL (``initdb`` +
``pg_ctl`` on a free port, as an unprivileged user) and a throw-away SeaweedFS bucket; a client thread samples at
2 Hz for the whole run and simulated drives are uploaded as the faults need them. Each fault of
``benchmarks._faults_inject.FAULTS`` runs once per round at a random moment of its stage (5 rounds; ``--quick``: 1),
the rounds' faults in a random order. After each: ``pwm replay check`` and the invariants of
``benchmarks._faults_invariants``. Before the faults, ``/healthz`` and ``/readyz`` are timed during a 200-request
sampling burst (target p99 <= 20 ms). The table is printed and written to ``docs/reliability.md``; each fault's line
says where its time went (waiting for its moment and through it, for sampling to recover, checking).

``python -m benchmarks.bench_faults --soak MINUTES``: the same stack and load with no fault, tracking each
process's RSS, open files, database connections and the data folders' size (``benchmarks._faults_soak``).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from sqlalchemy import func, select

from benchmarks._faults_drives import drives
from benchmarks._faults_inject import FAULTS, Context, FaultMissed, wait
from benchmarks._faults_invariants import verify
from benchmarks._faults_load import Sampler, health_burst
from benchmarks._faults_postgres import start_private_postgres
from benchmarks._faults_report import FaultRow, write_doc
from benchmarks._faults_soak import record_soak, soak
from benchmarks._faults_stack import GRID, LEASE_S, WORKERS, Stack
from benchmarks._results import (
    REPO,
    RESULTS_DIR,
    RunRecord,
    current_figures,
    record,
    run_record,
    take_figures,
    write_run,
)
from replay.schema import JobRow
from storage.seaweedfs import start_seaweedfs

DRIVE_CACHE = REPO / "var" / "bench-faults" / "drives"
RECOVER_LIMIT_S = 30.0
TRIES_PER_ROUND = 3


def _one(ctx: Context, sampler: Sampler, row: FaultRow) -> None:
    """One round of ``row``'s fault: inject, wait for sampling to answer again, verify. Prints where its time went.
    A fault whose moment did not come (the stage ended during the random delay) is tried again, up to
    ``TRIES_PER_ROUND`` times, so that each round counts one landed fault where the service lets it land."""
    for _ in range(TRIES_PER_ROUND):
        began = time.monotonic()
        try:
            start, end = FAULTS[row.fault](ctx)
        except FaultMissed as exc:
            row.missed += 1
            row.problems.append(f"missed: {exc}")
            print(f"  {row.fault}: missed ({exc})", flush=True)
            row.problems += _restart_dead(ctx.stack, row)
            continue
        except AssertionError as exc:  # the fault landed and the service misbehaved: a finding, not the end of the run
            row.times += 1
            row.problems.append(str(exc)[:200])
            print(f"  {row.fault}: PROBLEM {exc}", flush=True)
            row.problems += _restart_dead(ctx.stack, row)
            return
        _verify(ctx, sampler, row, began, start, end)
        return


def _verify(ctx: Context, sampler: Sampler, row: FaultRow, began: float, start: float, end: float) -> None:
    """After a fault that landed: how many requests it failed, when sampling recovered, the check and invariants."""
    row.times += 1
    injected = time.monotonic()
    # Past the target (and a request's period), "not recovered" is the finding: waiting longer measures nothing.
    deadline = end + RECOVER_LIMIT_S + 1.0 / sampler.rate_hz
    while sampler.recovered_at(end) is None and time.monotonic() < deadline:
        time.sleep(0.2)
    back = sampler.recovered_at(end)
    recover = (back - end) if back is not None else float("inf")
    window = sampler.window(start, end)
    failed = sum(1 for r in window if r.status != 200)
    row.failed += failed
    row.sent += len(window)
    row.recover_s = max(row.recover_s, max(0.0, recover))
    recovered = time.monotonic()
    check = ctx.stack.pwm("api", "replay", "check", "--json")
    served = {r.model_version for r in list(sampler.requests) if r.model_version}
    verdict = verify(ctx.stack.database_url, (check.returncode, check.stdout), ctx.expected, served, 3 * LEASE_S + 10)
    row.lost += verdict.missing
    row.duplicated += verdict.duplicated
    problems = list(verdict.problems)
    if recover > RECOVER_LIMIT_S:
        problems.append(f"sampling recovered after {recover:.0f} s")
    problems += _restart_dead(ctx.stack, row)
    row.checks_passed += int(verdict.ok and not problems)
    row.problems += problems
    print(
        f"  {row.fault}: {end - start:.1f} s, {failed}/{len(window)} requests failed, recovered in "
        f"{recover:.1f} s, lost {verdict.missing}, duplicated {verdict.duplicated}, "
        f"{'ok' if verdict.ok and not problems else 'PROBLEMS: ' + '; '.join(problems)}",
        flush=True,
    )
    print(
        f"    took {time.monotonic() - began:.0f} s: {injected - began:.0f} s to its moment and through it, "
        f"{recovered - injected:.0f} s waiting for sampling, {time.monotonic() - recovered:.0f} s checking "
        f"(pwm replay check {_check_seconds(check.stdout)})",
        flush=True,
    )


def _check_seconds(output: str) -> str:
    """The check's own time from its JSON report (the rest of its wall time is the command's start)."""
    try:
        return f"{float(json.loads(output)['seconds']):.1f} s"
    except (ValueError, KeyError, TypeError):
        return "?"


def _restart_dead(stack: Stack, row: FaultRow) -> list[str]:
    """Processes that exited on their own during the fault: each is a finding; started again (a supervisor would),
    so that the next fault meets the whole stack."""
    dead = [f"{name} exited with {proc.returncode}" for name, proc in stack.procs.items() if proc.poll() is not None]
    for name in [n for n, proc in stack.procs.items() if proc.poll() is not None]:
        stack.start(name)
    return dead


# The second burst's sampling clients run below the service: on the 2-core machine, clients at its priority take
# the CPU from its event loop that a robot's client, on the robot, would not (benchmarks.bench_faults_health).
CLIENT_NICENESS = 10


def _health(stack: Stack, grid_size: int) -> None:
    for niceness in (0, CLIENT_NICENESS):
        burst = health_burst(stack.url, grid_size, client_niceness=niceness)
        clients = f", clients niced by {niceness}" if niceness else ""
        print(
            f"health during a 200-request sampling burst{clients}: /healthz p99 {burst['healthz_p99_ms']:.1f} ms, "
            f"/readyz p99 {burst['readyz_p99_ms']:.1f} ms ({burst['probes']:.0f} probes; "
            f"{burst['sample_not_200']:.0f} sampling requests not 200; {burst['sample_rps']:.1f} samples/s)",
            flush=True,
        )
        for path in ("healthz", "readyz"):
            for stat in ("p99", "p50"):
                name = f"health /{path} {stat}{clients}"
                record(name, burst[f"{path}_{stat}_ms"], "ms", baseline="target", baseline_value=20.0)


@contextmanager
def _running(seed: int) -> Iterator[tuple[Context, Sampler]]:
    """The stack started on its private PostgreSQL and bucket, the sampler running and the first drive uploaded;
    everything stopped (and the work folder removed) at the end."""
    work = Path(tempfile.mkdtemp(prefix="pwm-faults-"))
    work.chmod(0o755)  # the PostgreSQL cluster's owner is another user
    postgres = start_private_postgres(work / "postgres")
    s3 = start_seaweedfs(work / "seaweedfs")
    stack = Stack(work / "hosts", postgres.url, s3)
    sampler: Sampler | None = None
    try:
        stack.mount_disks()
        if stack.no_disks:
            print(f"no small filesystems, so the disk-full faults are missed: {stack.no_disks}", flush=True)
        settings = stack.settings("api")
        ctx = Context(stack, postgres, drives(DRIVE_CACHE, settings), random.Random(seed))
        stack.pwm("api", "db", "upgrade")
        for name in ("api", *WORKERS):
            stack.start(name)
        wait(stack.api_up, 180, "pwm serve")
        sampler = Sampler(stack.url, settings.perception.grid_size)
        sampler.start()
        ctx.upload_next()  # the first round's data
        yield ctx, sampler
    finally:
        if sampler is not None:
            sampler.stop()
        stack.stop()
        s3.stop()
        postgres.stop()
    shutil.rmtree(work, ignore_errors=True)


def main(quick: bool) -> None:
    rounds = 1 if quick else 5
    seed = int(os.environ.get("PWM_BENCH_FAULTS_SEED", "31"))
    # PWM_BENCH_FAULTS_ONLY (words of fault names, comma-separated): a trial of those faults alone; records nothing.
    only = [w.strip().lower() for w in os.environ.get("PWM_BENCH_FAULTS_ONLY", "").split(",") if w.strip()]
    rows = {name: FaultRow(name) for name in FAULTS if not only or any(w in name.lower() for w in only)}
    began = time.monotonic()
    with _running(seed) as (ctx, sampler):
        print(f"stack up in {time.monotonic() - began:.0f} s", flush=True)
        burst = time.monotonic()
        _health(ctx.stack, GRID)
        print(f"health burst took {time.monotonic() - burst:.0f} s", flush=True)
        for r in range(rounds):
            order = list(rows)
            ctx.rng.shuffle(order)
            print(f"round {r + 1} of {rounds}: {', '.join(order)}", flush=True)
            for fault in order:
                _one(ctx, sampler, rows[fault])
    print(f"the run took {time.monotonic() - began:.0f} s", flush=True)
    if only:
        return
    for row in rows.values():
        row.record()
    doc = write_doc(run_record("faults", quick, current_figures()))
    print(doc.read_text())
    print(f"wrote {doc}")


def soak_main(minutes: float) -> None:
    """The same stack and load for ``minutes``, no fault: a drive uploaded whenever the queue is empty, to the end.
    (Uploads were capped at one a minute: on a busy machine the cap was reached at 24 of 30 minutes and the last
    samples measured an idle stack against a busy one after warm-up.)"""
    with _running(31) as (ctx, _):

        def load() -> None:
            with ctx.db() as session:
                busy = session.scalar(select(func.count()).where(JobRow.status.in_(["queued", "running"])))
            if not busy:
                ctx.upload_next()

        soaked = soak(ctx.stack, minutes, on_sample=load)
    for name, value in soaked.figures().items():
        print(f"soak {name}: {value:.3g}")
    for name, minute in soaked.exited().items():  # the figures above cover each such process until it stopped
        print(f"soak: {name} stopped answering after minute {minute:.1f}")
    record_soak(soaked, minutes)
    print(f"wrote {write_run(RESULTS_DIR, 'faults_soak', False, take_figures())}")
    faults = RESULTS_DIR / "faults.json"
    if faults.is_file():  # the reliability page shows the fault table and the soak together
        print(f"wrote {write_doc(RunRecord.from_json(faults.read_text()))}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_faults", description=__doc__)
    parser.add_argument("--soak", type=float, metavar="MINUTES", required=True, help="soak for MINUTES, no faults")
    soak_main(parser.parse_args().soak)
