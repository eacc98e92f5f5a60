"""``pwm replay stats|check|release|vacuum``: look into the replay buffer and keep it healthy."""

from __future__ import annotations

import argparse

from cli.arguments import add_action, add_actions
from cli.output import emit, progress_to
from service.runtime import open_buffer  # keeps replay.buffer itself lazy
from service.settings import Settings
from service.upload_parts import stale_parts, sweep_stale_parts

HELP = "replay buffer: statistics, integrity check, release of repaired samples, vacuum"
DESCRIPTION = (
    "The replay buffer holds every BEV sample ingested from drive logs: rows in the database "
    "(PWM_DATABASE_URL), arrays in content-addressed blob files under the data folder."
)


def register(parser: argparse.ArgumentParser) -> None:
    actions = add_actions(parser)
    stats = add_action(
        actions,
        "stats",
        run_stats,
        "totals, per split and per log, observed-fraction histogram, pseudo-GT coverage, counters",
        description="Statistics computed with SQL aggregates (fast even for 100,000 samples).",
        json="the statistics",
    )
    stats.add_argument("--logs", action="store_true", help="also list every log (human output)")
    check = add_action(
        actions,
        "check",
        run_check,
        "verify every row's blobs exist and hash right; exit 1 with a list when not",
        json="the report",
        description="Reads every blob a row names, checks its sha256 and decodes it, and checks that the "
        "counters, slots and priority trees add up. Orphan blobs (no row names them) are reported, not errors: "
        "`pwm replay vacuum` removes them. So are stale upload files (.part files a killed upload left under "
        "uploads/.incoming, older than upload_part_grace_s). Quarantined samples are listed, not errors: "
        "`pwm replay release` gives back those whose blob was repaired.",
    )
    check.add_argument(
        "--quarantine",
        action="store_true",
        help="handle each missing or corrupt blob found as a read would: quarantine the samples whose own blob it "
        "is, drop it where it is a pseudo ground truth (regenerated later); then check again and exit by that",
    )
    add_action(
        actions,
        "release",
        run_release,
        "release quarantined samples whose blob verifies again; exit 1 with a list of those that do not",
        json="the report",
        description="After the bytes of a quarantined sample's blob were repaired (restored from a backup, or the "
        "object store healed): reads every quarantined sample's blob again, checks its sha256 and decodes it, and "
        "releases those that verify, in one transaction, so they are drawn again. The others stay quarantined, named "
        "with what is still wrong. A released sample whose pseudo ground truth does not verify loses it, and the next "
        "`pwm pseudo-gt regenerate` rebuilds it.",
    )
    add_action(
        actions,
        "vacuum",
        run_vacuum,
        "remove orphan blobs and temporary files, rebuild priority trees, VACUUM the database",
        json="the report",
        description="Also removes stale upload files (.part files older than upload_part_grace_s; younger ones may "
        "belong to an upload in progress).",
    )


def _mib(n: int) -> str:
    return f"{n / 2**20:.1f} MiB"


def run_stats(args: argparse.Namespace, settings: Settings) -> int:
    with open_buffer(settings) as buffer:
        stats = buffer.stats()
    per_split = "  ".join(f"{name}={s.samples} ({s.logs} logs)" for name, s in stats.per_split.items())
    lines = [
        f"{stats.samples} samples from {stats.logs} logs, {_mib(stats.bytes)} on disk  {per_split}",
        f"pseudo-GT coverage {stats.pseudo_gt.coverage:.0%} {stats.pseudo_gt.versions}  "
        f"sampled {stats.counters['sampled']} times in {stats.counters['sample_calls']} batches  "
        f"inserted {stats.counters['inserted']}  evicted {stats.counters['evicted']}  "
        f"dropped {stats.counters['dropped']}  duplicates {stats.counters['duplicates']}  "
        f"quarantined {stats.quarantined}",
    ]
    if args.logs:
        lines += [
            f"  log {s.log_id:>5} {s.split:<5} {s.status:<9} {s.samples:>7} samples {_mib(s.bytes):>10}"
            f"  {s.original_name}"
            for s in stats.per_log
        ]
    emit(stats, args.json, "\n".join(lines))
    return 0


def run_check(args: argparse.Namespace, settings: Settings) -> int:
    with open_buffer(settings) as buffer:
        report = buffer.check()
        handled = buffer.quarantine_found(report) if args.quarantine and report.bad_blobs else None
        if handled is not None:
            report = buffer.check()  # what the buffer is like now decides the exit code
    parts = stale_parts(settings.upload_dir, settings.upload_part_grace_s)
    summary = (
        f"{'ok' if report.ok else 'PROBLEMS'}: {report.rows_checked} rows, {report.blobs_checked} blobs checked, "
        f"{len(report.problems)} problems, {len(report.quarantined)} quarantined samples, "
        f"{report.orphan_blobs} orphan blobs, {len(parts.parts)} stale upload "
        f"files ({_mib(parts.stale_bytes)}) ({report.seconds:.1f} s)"
    )
    # Stale uploads, like orphan blobs, are reported but are no error: vacuum removes them.
    result = {**report.model_dump(mode="json"), "stale_uploads": [p.model_dump() for p in parts.parts]}
    lines = [summary, *report.problems, *report.quarantined]
    if handled is not None:
        result["quarantine"] = handled.model_dump()
        lines.insert(
            0,
            f"handled {handled.blobs} bad blobs: {handled.samples_quarantined} samples quarantined, "
            f"{handled.x_star_dropped} pseudo ground truths dropped (regenerated later)",
        )
    emit(result, args.json, "\n".join(lines))
    return 0 if report.ok else 1


def run_release(args: argparse.Namespace, settings: Settings) -> int:
    with open_buffer(settings) as buffer, progress_to("verify blobs", unit="blob") as on_progress:
        report = buffer.release(on_progress)
    summary = (
        f"{'ok' if report.ok else 'STILL QUARANTINED'}: {len(report.released)} of {report.quarantined} quarantined "
        f"samples released, {len(report.remaining)} still quarantined, {report.blobs_checked} blobs checked, "
        f"{len(report.x_star_dropped)} pseudo ground truths to regenerate ({report.seconds:.1f} s)"
    )
    emit(report, args.json, "\n".join([summary, *report.remaining]))
    return 0 if report.ok else 1


def run_vacuum(args: argparse.Namespace, settings: Settings) -> int:
    with open_buffer(settings) as buffer:
        report = buffer.vacuum()
    parts = sweep_stale_parts(settings.upload_dir, settings.upload_part_grace_s)
    result = {
        **report.model_dump(mode="json"),
        "stale_uploads_removed": parts.removed,
        "stale_upload_bytes": parts.removed_bytes,
    }
    emit(
        result,
        args.json,
        f"removed {report.orphans_removed} orphan blobs ({_mib(report.orphan_bytes)}), "
        f"{report.temp_files_removed} temporary files and {parts.removed} stale upload files "
        f"({_mib(parts.removed_bytes)}); kept {report.blobs_kept}; {report.database} done",
    )
    return 0
