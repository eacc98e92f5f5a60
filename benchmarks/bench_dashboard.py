"""The dashboard's data calls at many logs, against ``/healthz`` measured in the same run.

Figures: the server time (median and p95 over repetitions, milliseconds) of each JSON call the overview page makes
every few seconds (``/readyz``, ``/v1/models/current``, ``/v1/training``, ``/v1/replay/stats?per_log=false``) and
of the replay-buffer page's per-log table (``/v1/logs`` pages: newest first, by samples, the last page, one status)
and charts (``/v1/replay/timeline``), each as a ratio to ``/healthz`` (no I/O: the cost of the HTTP stack alone).
Target (issue 19): every one under 100 ms at 10,000 logs.

The app runs in this process under Starlette's test client (the ASGI stack, routes, database and JSON encoding,
no socket): that is the server's time without the network. The logs, their ingestion jobs and two samples per log
are bulk-inserted with SQL (realistic column values, shared blob keys): none of these calls reads a blob, and
ingesting 10,000 real drives would take hours. Quick mode: 500 logs.
"""

from __future__ import annotations

import datetime as dt
import statistics
import tempfile
import time
from pathlib import Path

from fastapi.testclient import TestClient
from sqlalchemy import insert

from api.app import create_app
from replay import maintenance
from replay.db import make_engine
from replay.migrate import upgrade
from replay.schema import JobRow, LogRow, SampleRow
from service.settings import load_settings

TARGET_MS = 100.0
SAMPLES_PER_LOG = 2
STATUSES = ("ok", "ok", "ok", "partial", "refused", "too_short", "ok", "failed")

OVERVIEW = ("/readyz", "/v1/models/current", "/v1/training", "/v1/replay/stats?per_log=false")
TABLE = (
    "/v1/logs?limit=50",
    "/v1/logs?limit=50&sort=samples&order=desc",
    "/v1/logs?limit=50&sort=name&order=asc&offset={last}",
    "/v1/logs?limit=50&status=refused",
    "/v1/replay/timeline?points=200",
)


def fill(url: str, logs: int) -> None:
    """``logs`` drive logs with one ingestion job each and ``SAMPLES_PER_LOG`` samples (see the docstring)."""
    engine = make_engine(url)
    upgrade(engine)
    start = dt.datetime.now(dt.UTC) - dt.timedelta(days=30)
    with engine.begin() as conn:
        log_rows, job_rows, sample_rows = [], [], []
        for k in range(logs):
            status = STATUSES[k % len(STATUSES)]
            at = start + dt.timedelta(minutes=4 * k)
            usable = status in ("ok", "partial")
            split = "val" if k % 5 == 0 else "train"
            log_rows.append(
                {
                    "id": k + 1,
                    "sha256": f"{k:064x}",
                    "original_name": f"drive-{k:05d}.mcap",
                    "path": None,
                    "size_bytes": 10_000_000 + 137 * k,
                    "status": status,
                    "split": split,
                    "world": "grid" if k % 3 == 0 else None,
                    "frames": 200,
                    "frames_skipped": 0,
                    "samples": SAMPLES_PER_LOG if usable else 0,
                    "path_length_m": 150.0,
                    "progress": 1.0,
                    "error": None if usable else "no usable point cloud",
                    "info": {},
                    "created_at": at,
                    "updated_at": at,
                }
            )
            job_rows.append(
                {
                    "kind": "ingest",
                    "status": "failed" if status == "failed" else "done",
                    "payload": {"log_id": k + 1, "path": f"/uploads/{k:064x}.mcap", "sha256": f"{k:064x}"},
                    "progress": {"stage": "done", "frames": 200, "frames_total": 200},
                    "result": {},
                    "attempts": 1,
                    "created_at": at,
                    "updated_at": at,
                }
            )
            for j in range(SAMPLES_PER_LOG if usable else 0):
                i = len(sample_rows)
                sample_rows.append(
                    {
                        "log_id": k + 1,
                        "seq": i,
                        "slot": i,
                        "log_slot": j,
                        "content_hash": f"{i:064x}",
                        "frame_index": 10 * j,
                        "timestamp_ns": i,
                        "pose_x": 0.0,
                        "pose_y": 0.0,
                        "pose_yaw": 0.0,
                        "split": split,
                        "grid_size": 64,
                        "observed_past": 0.4,
                        "observed_full": 0.8,
                        "observed_past_bin": 4,
                        "observed_full_bin": 8,
                        "labels_source": "geometric",
                        "odometry": "kiss-icp",
                        "extras": {},
                        "blob_key": f"{i % 97:064x}",
                        "blob_bytes": 12_000,
                        "x_star_key": None,
                        "x_star_bytes": 0,
                        "pseudo_gt_version": None,
                        "priority": 1.0,
                        "times_sampled": 0,
                        "last_loss": None,
                        "created_at": at,
                    }
                )
        conn.execute(insert(LogRow.__table__), log_rows)
        conn.execute(insert(JobRow.__table__), job_rows)
        if sample_rows:
            conn.execute(insert(SampleRow.__table__), sample_rows)
        maintenance.rebuild_trees(conn)
    engine.dispose()


def timed(client: TestClient, path: str, reps: int) -> tuple[float, float]:
    """Median and p95 milliseconds of ``reps`` GETs (after one warm-up call)."""
    client.get(path)
    times = []
    for _ in range(reps):
        started = time.perf_counter()
        response = client.get(path)
        times.append((time.perf_counter() - started) * 1000.0)
        assert response.status_code in (200, 503), (path, response.status_code, response.text[:200])
    times.sort()
    return statistics.median(times), times[min(len(times) - 1, int(0.95 * len(times)))]


def main(quick: bool) -> None:
    logs = 500 if quick else 10_000
    reps = 10 if quick else 30
    with tempfile.TemporaryDirectory(prefix="pwm-bench-dashboard-") as tmp:
        data_dir = Path(tmp)
        url = f"sqlite:///{data_dir / 'pwm.db'}"
        started = time.perf_counter()
        fill(url, logs)
        print(f"filled {logs} logs (up to {logs * SAMPLES_PER_LOG} samples) in {time.perf_counter() - started:.1f} s")
        settings = load_settings(data_dir=data_dir, database_url=url, scheduler={"enabled": False})
        last = max(0, logs - 50)
        with TestClient(create_app(settings)) as client:
            anchor, anchor_p95 = timed(client, "/healthz", reps)
            print(f"anchor /healthz: median {anchor:.2f} ms, p95 {anchor_p95:.2f} ms")
            worst = 0.0
            for group, paths in (("overview", OVERVIEW), ("per-log table", TABLE)):
                print(f"{group} at {logs} logs:")
                for template in paths:
                    path = template.format(last=last)
                    median, p95 = timed(client, path, reps)
                    worst = max(worst, p95)
                    verdict = "ok" if p95 < TARGET_MS else "OVER"
                    print(
                        f"  {path:52s} median {median:7.2f} ms  p95 {p95:7.2f} ms  "
                        f"({median / anchor:5.1f}x /healthz)  {verdict}"
                    )
            page = client.get("/v1/logs?limit=50").json()
            assert page["total"] == logs and len(page["items"]) == min(50, logs)
        verdict = "met" if worst < TARGET_MS else "MISSED"
        print(f"worst p95 {worst:.2f} ms against the {TARGET_MS:.0f} ms target: {verdict}")
