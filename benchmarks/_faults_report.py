"""The fault benchmark's table: one row per fault, recorded as figures (``benchmarks._results``) so that the results
JSON holds it, and ``docs/reliability.md`` rendered from those figures: ``python -m benchmarks._faults_report``
re-renders it from ``benchmarks/results/faults.json``."""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

from benchmarks._results import REPO, RESULTS_DIR, Figure, RunRecord, record

DOC = REPO / "docs" / "reliability.md"
SOAK_JSON = RESULTS_DIR / "faults_soak.json"  # written by `python -m benchmarks.bench_faults --soak MINUTES`
PREFIX = "fault: "
COLUMNS = ("times", "requests failed", "recover s", "data lost", "duplicated samples", "checks passed")


@dataclass
class FaultRow:
    fault: str
    times: int = 0
    missed: int = 0  # rounds whose moment never came
    failed: int = 0  # sampling requests not answered 200 during the fault's window
    sent: int = 0
    recover_s: float = 0.0  # the longest, fault's end to sampling answering again
    lost: int = 0
    duplicated: int = 0
    checks_passed: int = 0
    problems: list[str] = field(default_factory=list)

    def record(self) -> None:
        name = f"{PREFIX}{self.fault}"
        record(f"{name} | times", self.times, "rounds", baseline="rounds missed", baseline_value=self.missed)
        record(f"{name} | requests failed", self.failed, "requests", baseline="sent", baseline_value=self.sent)
        record(f"{name} | recover s", self.recover_s, "s", baseline="target", baseline_value=30.0)
        record(f"{name} | data lost", self.lost, "samples", baseline="target", baseline_value=0.0)
        record(f"{name} | duplicated samples", self.duplicated, "samples", baseline="target", baseline_value=0.0)
        record(
            f"{name} | checks passed",
            self.checks_passed,
            "rounds",
            baseline="rounds",
            baseline_value=self.times,
            note="; ".join(self.problems)[:300],
        )


# What the runs found beyond the table, and what became of it (kept with the renderer: the table changes each run,
# these only when a finding does).
FINDINGS = """\
## Findings

- **A PostgreSQL restart took both workers down** (fixed): a job that crashed while the database was down could
  not record its failure, and that error left the worker's loop, so the process exited. The loop now logs it,
  waits and goes on; the job resumes once its lease expires (`tests/service/test_worker_database_restart.py`).
- **Probes during a sampling burst**: met on a quiet machine, not under the fault run's load (open). `/readyz`
  pinged the database on every probe, a hop to a worker thread and back that waited for the interpreter lock the
  sampling requests' parsing and encoding hold; it now answers from a monitor thread that pings every
  `api.readiness_interval_s` (1 s) and is not ready once that answer is older than 3 intervals + 2 s
  (`tests/api/test_readiness.py`: 503 within seconds of the database going away, 200 again after). Worker
  processes nice themselves (`threads.worker_niceness`, 10; `tests/service/test_worker_priority.py`), so a round
  trained beside the API leaves its loop the CPU; the API's sampling and loading threads were niced already. The
  prober and the sampling clients are processes of their own, as an orchestrator's probe and a robot are, and the
  prober times only the burst. `python -m benchmarks faults_health` (full mode, quiet 2-core machine, every arm
  twice): worst of `/healthz` and `/readyz` p99 14.5 ms on the default (ONNX Runtime; 12.9 and 16.1 ms), 14.5 ms
  on PyTorch, 13.9 ms with PyTorch inference at the loop's priority, and 7.5 ms with the sampling clients niced
  below the service (4 client threads that encode and decode bodies at the service's priority take CPU from its
  loop that a remote client would not); medians 1.4-3.4 ms. The backend made no difference to the probes (ONNX
  Runtime samples 33-36 requests/s against 19-27). The fault run's burst is measured both ways too: in the quick
  run of `.ci/run` at `c5df200`, beside a soak of its own stack (two stacks on 2 cores), `/healthz` p99 31.4 ms
  and `/readyz` 22.8 ms with clients at the service's priority, 21.2 and 14.5 ms with them niced. What is left is
  the loop waiting for a core on a machine running two services and a load generator; next: sampling in a process
  of its own, so that the API's interpreter holds nothing but the loop.
- **SIGSTOP past the lease was missed** in every quick run of the previous session (fixed): the frozen worker's
  ingestion job, still `running` with its lease run out, waited for the other worker's whole round, because a
  training job gave way only to *queued* ingestion. It now gives way to any ingestion another worker could claim
  (queued, or past its lease), so the job is taken over within a lease and a second
  (`tests/service/test_uploads_first.py`). A round's x_star regeneration did not give way at all; it now stops
  between batches for a queued upload and resumes where it stopped, with the stage 1 it trained. Stage 1's own
  training and a road-labeller job's collection and training now give way too, once each (they start over, so a
  second yield could starve them; `tests/service/test_yield_once.py`), and the labeller's re-labelling between
  logs every time (`tests/service/test_road_labeller.py`). An ingestion, and a training or evaluation that already
  gave way once, still run to their end, so the fault can miss its moment while the other worker is in one of
  those; the benchmark then tries the fault again (3 tries a round). A miss also says whether the job's row was
  locked, what was left of its lease and which database sessions sat in an open transaction. That explained the
  misses in which the other worker ran a whole round and never took the job: the job's row read `done, attempt 1`,
  by the worker that was to be frozen, unlocked, with no open transaction. The drive's ingestion had ended during
  the fault's random delay, before the SIGSTOP landed, so there was nothing to take over; the fault waited 60 s for
  it all the same. It now reports such a miss at once and tries again (a benchmark defect, not the service's).
  The other misses are the service's (open): in the final quick run of this stop two tries read the job `running`,
  lease over 50 s ago, row unlocked, while the live worker's session had been waiting 60 s in
  `SELECT pg_advisory_lock(...)` (the replay buffer's writer lock) held by the frozen worker's session, `idle in
  transaction` since the SIGSTOP. A worker frozen inside a buffer write blocks every other writer (the live one was
  regenerating x_star, so it reached no point where it could give way or claim). Next: end such a session from the
  server (`idle_in_transaction_session_timeout` about the lease on the workers' connections, checked against the
  transactions that legitimately stay open while blobs are written), with a test that a frozen writer's lock goes.
  In the full run above 4 of 9 tries missed (the other worker did not take the job over within 3 leases + 30 s)
  and every round landed within its 3 tries. A run of the SIGSTOP fault alone (5 rounds) landed 5 of 5, taken
  over 9.5-11.4 s after the SIGSTOP.
- **A checkpoint folder half-written by a SIGKILLed worker** stayed in its run folder (a whole checkpoint's bytes);
  a full-disk fault after it counted it as its own failed write's. Retention now removes temporaries unchanged for
  an hour (`tests/service/test_retention.py`), and the full-disk check counts only temporaries of its own window.
- **A corrupt checkpoint in the bucket** was refused by every host that downloaded it (sha256 of the manifest),
  but the worker that trained it scored it from its own copy and promoted it, so an API started afterwards found
  only the corrupt promoted version and served no model (`/readyz` 503) until a later round promoted a sound one;
  the first quick run's later faults all showed sampling not recovering for that reason (fixed). Every promotion now
  checks the stored copy against its manifest first; a corrupt one is `quarantined` (status, and the reason in its
  metrics), never promoted, and the round's evaluate job ends with outcome `quarantined`. A host whose download
  fails its sha256 quarantines the version too, and quarantining the promoted version rolls back to the newest
  earlier promoted version whose stored copy verifies (finally the shipped base), recorded as `restored`: an API
  (re)started then loads that one (`tests/service/test_corrupt_checkpoints.py`).
- **A corrupt stored upload** was refused by its sha256 but retried to its last attempt (fixed): a mismatch now
  fails the ingestion job at once, the object moves below `uploads/quarantine/` with a note (expected and actual
  sha256, when), the log row is `failed` with the reason, and the same log uploaded again is ingested afresh
  (`tests/service/test_corrupt_uploads.py`).
- **A corrupt sample blob** was named by `pwm replay check` and failed every read (fixed): the first read that
  fails the sha256 quarantines every sample whose blob it is (row, slots and bytes kept for inspection); draws,
  training, scoring and the where-next map read around it, `pwm replay stats` counts it and `pwm replay check`
  names it while the buffer stays consistent (`tests/replay/test_quarantine.py`, SQLite and PostgreSQL). Once the
  bytes are repaired, `pwm replay release` verifies them and gives the sample back (exit 1 while any stays
  quarantined). A corrupt pseudo ground truth (a blob of its own, derived from x_full) quarantines nothing: it is
  dropped and deleted, and the next stale regeneration rebuilds it (`tests/replay/test_quarantine_*.py`). Until
  a read came across it, every `pwm replay check` named it again (fixed): `pwm replay check --quarantine` handles
  what the check found at once, the same way (`tests/replay/test_cli.py`).
- **A full disk** (the API's data folder and each worker's world-model checkpoints on a filesystem of their own,
  filled by a filler file): an upload that met it was a 500 and is now a 507 `insufficient-storage` problem
  with `Retry-After` that keeps no part file and no row (`tests/api/test_disk_full.py`). A fine-tune whose checkpoint
  could not be written or published crashed and used up its attempts within a second, so the round was lost; an
  ingestion whose blobs found no room failed its log for good. A job that meets a full disk now goes back to the
  queue uncounted and its worker waits (1 s, doubling to 60 s) before the next claim; nothing half-written stays, the
  API serves the model it has, and once space is freed the job resumes from what it wrote
  (`tests/service/test_worker_disk_full.py`).
- **A worker's checkpoint folder only grows**: every round keeps its run's checkpoints (two here) beside the version
  it publishes, and every host keeps each version it downloaded, ~110 MB apiece for a model of the shipped base's
  size. A first try with 512 MB filesystems filled them within two rounds, with no fault injected, and the workers
  then postponed the round's fine-tune every minute (fixed: `service/retention.py` removes finished rounds' run
  folders and prunes old versions locally and in the bucket; published versions hold config, EMA and state only).
  Two 30-minute soaks on the 2-core machine, each beside other work: before retention the data folders grew 6.8 GB,
  with it 1.2 GB (uploads, the buffer and the versions kept are what still grows).
- **Every PyTorch sampling pass left a reference cycle holding the decoder** (fixed): the decoder's recursive closure
  held itself in its own cell, so each pass's activations and, through them, the decoder's weights stayed alive until
  the interpreter's next full collection, which in a process of millions of objects comes minutes apart. A census of
  the soaking API (through gdb) counted 10 live networks before `gc.collect()` and 1 after: the API's RSS was a
  sawtooth of ~9 minutes, ~10 MB a swap, and the previous session's soak read 302 MB/h from it. The recursion is a
  method now (`tests/worldmodel/test_model.py::test_sampling_leaves_no_reference_cycle_that_keeps_the_model`, which
  fails without it); ONNX Runtime's path had no such cycle. Earlier on the way: the request batcher held the last
  pass's model while it waited (`tests/service/test_memory_release.py`); freed heap goes back to the OS after a swap
  and after a worker's jobs, with malloc capped at 2 arenas (`python -m benchmarks memory`); the soak's figures are a
  robust slope through per-window minima and medians of the first and last 10 %, and its load runs to its end.
- **The workers' RSS slopes still miss 5 MB/h** (open). The 60-minute soak above, after the fix (beside a CI run for
  its first 25 minutes and other tests for a few more): the API's per-window minima 573, 572, 573, 574, 575, 575, 574,
  576 MB (4.4 MB/h, met; a 30-minute soak just before read 11.5 MB/h from 3 MB in 24 minutes, flat for its last 15);
  the workers' 558 -> 568 and 560 -> 568 MB (10.3 and 10.0 MB/h, a steady ~10 MB an hour). A census of the Python heap
  of both soaking workers, 20 minutes apart (through gdb), found their object counts flat (460,848 -> 459,822 and
  461,851 -> 459,566), so what grows is native memory (the allocator's fragments, the math libraries' caches) and not
  Python objects. Since then, measured on two more soaks (so far without a fix): it is anonymous memory (the soak
  now records each process's anonymous RSS beside its RSS: a 50-minute soak read API 5.4, workers 12.2 and 8.5 MB/h
  of RSS and the same slopes of anonymous memory, so no mapped file grows); malloc's own statistics (`mallinfo2`,
  read through gdb 31 minutes apart) were flat: in use 148 -> 149 and 173 -> 165 MB, arenas 460 -> 456 and
  443 -> 466 MB (most of it free and not resident after the trim); and Python's own allocations are flat too: with
  `tracemalloc` in both workers from their start (a 22-minute soak), what was allocated outside the running job and
  still alive grew 0.18 MB in 11 minutes (~1 MB/h: `urllib`'s and botocore's bounded caches), against ~10 MB/h of
  RSS. So the growth is anonymous memory that neither malloc's arenas nor Python's traced allocations hold: left are
  pymalloc's own arenas (freed only when empty, which `tracemalloc` does not see), thread stacks and the math
  libraries' own mappings. Next: `/proc/PID/smaps` read at two troughs, to name the mapping that grows. The second
  of those gdb reads crashed one soaking worker (a segfault in psycopg's C extension while gdb had it stopped): the
  diagnosis's, not the service's, but it made that soak's end figures fail, since a process that exited left a
  series shorter than the others (fixed: such a process holds NaN from then on and the soak names it).
  Database connections 1.0 (met). Open files: each process's level is unchanged (API 16, each worker 25 at both ends:
  ratios 1.00), but the stack's sum reads 0.879 against 0.9, because in the last 10 % of samples the workers were
  between jobs (16 open) more often than just after warm-up; the per-process levels were computed from the series
  after the run (the soak records them from now on).
- Leases of 3 s were lost to heartbeats starved of CPU on the busy machine (a live worker's job taken over); the
  benchmark runs with 10 s leases, the product's default is 60 s.
"""


def _rows(figures: list[Figure]) -> dict[str, dict[str, Figure]]:
    rows: dict[str, dict[str, Figure]] = {}
    for f in figures:
        if f.name.startswith(PREFIX) and " | " in f.name:
            fault, column = f.name[len(PREFIX) :].rsplit(" | ", 1)
            rows.setdefault(fault, {})[column] = f
    return rows


def render(run: RunRecord, soak: RunRecord | None = None) -> str:
    lines = [
        "<!-- Generated by `python -m benchmarks faults` (or `python -m benchmarks._faults_report` from "
        "benchmarks/results/faults.json): edit the benchmark, not this file. -->",
        "# Reliability: what pwm survives while it works",
        "",
        "`python -m benchmarks faults` runs the service as deployed (`pwm serve` and two `pwm worker` processes, each "
        "running the continual policy) on a private PostgreSQL and a SeaweedFS bucket, with a client sampling at a "
        "fixed rate and simulated drives uploaded, and injects each fault below at a random moment of its stage. "
        "After every fault it runs `pwm replay check` and checks the invariants: every accepted upload holds "
        "exactly the samples an undisturbed ingestion makes of it, at most one version is promoted and every served "
        "version was promoted, no job is left running past its lease. *Requests failed* counts sampling requests "
        "not answered 200 during the fault; *recover* is the longest time from a fault's end until sampling "
        "answered again (target 30 s).",
        "",
        f"Measured {run.date} at `{run.commit}` on {run.machine.cores} cores ({run.machine.cpu_model}), "
        f"{'quick mode (one round of each fault)' if run.quick else 'full mode'}: `{run.command}`.",
        "",
        "| fault | times | requests failed | time to recover | data lost | duplicated samples | check |",
        "|---|---|---|---|---|---|---|",
    ]
    for fault, cols in _rows(run.figures).items():
        times = cols["times"]
        missed = f" ({times.baseline_value:.0f} missed)" if times.baseline_value else ""
        failed = cols["requests failed"]
        passed = cols["checks passed"]
        verdict = f"{passed.value:.0f}/{times.value:.0f} passed" + (f": {passed.note}" if passed.note else "")
        lines.append(
            f"| {fault} | {times.value:.0f}{missed} | {failed.value:.0f} of {failed.baseline_value or 0:.0f} "
            f"| {cols['recover s'].value:.1f} s | {cols['data lost'].value:.0f} "
            f"| {cols['duplicated samples'].value:.0f} | {verdict} |"
        )
    health = [f for f in run.figures if f.name.startswith("health ")]
    if health:
        lines += ["", "## Health checks during a 200-request sampling burst", ""]
        lines += ["| figure | value | target |", "|---|---|---|"]
        lines += [f"| {f.name} | {f.value:.1f} {f.unit} | {f.baseline_value} {f.baseline_unit} |" for f in health]
    if soak is not None:
        lines += ["", *_soak_lines(soak)]
    return "\n".join(lines) + "\n\n" + FINDINGS


def _soak_lines(soak: RunRecord) -> list[str]:
    """The soak's figures against their targets: RSS slope <= 5 MB/h per process, open files and database
    connections at the end within 10 % of their level after warm-up."""
    minutes = next((f.value for f in soak.figures if f.name == "soak minutes"), None)
    lines = [
        "## Soak: the same stack and load, no fault",
        "",
        f"Measured {soak.date} at `{soak.commit}` on {soak.machine.cores} cores: `{soak.command}`"
        + (f" ({minutes:.0f} minutes; the first 20 % is warm-up)." if minutes is not None else "."),
        "",
        "| figure | value | target |",
        "|---|---|---|",
    ]
    for f in soak.figures:
        if f.name == "soak minutes":
            continue
        target = "" if f.baseline_value is None else f"{f.baseline_name} {f.baseline_value:g} {f.baseline_unit}"
        lines.append(f"| {f.name} | {f.value:.3g} {f.unit} | {target} |")
    return lines


def _soak() -> RunRecord | None:
    return RunRecord.from_json(SOAK_JSON.read_text()) if SOAK_JSON.is_file() else None


def write_doc(run: RunRecord, out: Path = DOC) -> Path:
    out.write_text(render(run, _soak()))
    return out


def losses(run: RunRecord) -> list[str]:
    """The faults after which data was lost or samples duplicated: what must never happen, however busy the
    machine (missed moments and slow recovery depend on the machine's load, so they are reported, not failed)."""
    out = []
    for fault, cols in _rows(run.figures).items():
        lost, duplicated = cols["data lost"].value, cols["duplicated samples"].value
        if lost or duplicated:
            out.append(f"{fault}: {lost:.0f} samples lost, {duplicated:.0f} duplicated")
    return out


def main(argv: list[str] | None = None) -> int:
    """Re-render docs/reliability.md from benchmarks/results/faults.json, or with ``--check FILE`` exit 1 when the
    run in FILE lost or duplicated data (CI runs the quick mode and this check)."""
    args = argv if argv is not None else sys.argv[1:]
    if args[:1] == ["--check"] and len(args) == 2:
        run = RunRecord.from_json(Path(args[1]).read_text())
        bad = losses(run)
        for line in bad:
            print(f"faults: {line}", file=sys.stderr)
        print(f"faults: {len(_rows(run.figures))} faults, {'data lost or duplicated' if bad else 'nothing lost'}")
        return 1 if bad else 0
    source = RESULTS_DIR / "faults.json"
    if not source.is_file():
        print(f"no {source}: run python -m benchmarks faults --json-out benchmarks/results", file=sys.stderr)
        return 2
    print(f"wrote {write_doc(RunRecord.from_json(source.read_text()))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
