"""Issue 17, item 12: the same log with the same settings gives byte-identical samples in two fresh processes, so
the buffer's content-hash deduplication recognises a re-ingested log. KISS-ICP runs on one thread (the settings'
``threads.ingestion`` and ``IngestConfig.icp_threads`` default): more threads sum in a varying order."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

from tests.perception.test_ingest import write_drive

ROOT = Path(__file__).resolve().parents[2]

# A fresh interpreter per ingestion: the settings' defaults (KISS-ICP odometry), its own buffer, and the content
# hashes (and frame indices) the buffer stored, in frame order.
_INGEST = textwrap.dedent(
    """
    import json, sys
    from pathlib import Path
    from sqlalchemy import select
    from replay.buffer import ReplayBuffer
    from replay.schema import SampleRow
    from service.ingestion import ingest_into_buffer
    from service.settings import load_settings

    data_dir = Path(sys.argv[2])
    settings = load_settings(
        data_dir=data_dir, perception={"past_m": 10.0, "future_m": 10.0, "stride_m": 3.0, "grid_size": 64}
    )
    with ReplayBuffer(settings.resolved_database_url, settings.blob_dir) as buffer:
        report = ingest_into_buffer(Path(sys.argv[1]), buffer, settings)
        with buffer.engine.connect() as conn:
            rows = conn.execute(select(SampleRow.frame_index, SampleRow.content_hash).order_by(SampleRow.frame_index))
            print(json.dumps({"odometry": report.odometry, "samples": [list(r) for r in rows]}))
    """
)


def _ingest(log: Path, data_dir: Path) -> dict[str, object]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONHASHSEED": "random"}
    env.pop("PWM_CONFIG", None)
    done = subprocess.run(
        [sys.executable, "-c", _INGEST, str(log), str(data_dir)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    result: dict[str, object] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def test_two_fresh_processes_store_identical_samples(tmp_path: Path) -> None:
    log, _, _ = write_drive(tmp_path / "street.mcap", n_frames=40)
    first = _ingest(log, tmp_path / "a")
    second = _ingest(log, tmp_path / "b")
    assert first["odometry"] == "kiss-icp"
    samples = first["samples"]
    assert isinstance(samples, list) and len(samples) >= 4
    assert second["samples"] == samples
