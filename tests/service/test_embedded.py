"""The embedded default's bootstrap: simulated drives on an empty buffer, queued like uploads, with a validation
drive guaranteed so the promotion gate has something to compare on."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.cli import main
from service.embedded import bootstrap_logs, queue_local_log
from service.runtime import open_runtime
from service.settings import load_settings


def test_bootstrap_simulates_once_and_guarantees_a_validation_drive(data_dir: Path, sqlite_url: str) -> None:
    settings = load_settings(
        data_dir=data_dir,
        database_url=sqlite_url,
        scheduler={"bootstrap_logs": 2, "bootstrap_duration_s": 2.0},
        replay={"val_fraction": 0.01},  # by hash alone both drives would almost surely train
    )
    rt = open_runtime(settings)
    try:
        ids = bootstrap_logs(rt)
        assert len(ids) == 2
        logs = {record.id: record for record in rt.buffer.logs()}
        assert sorted(logs) == sorted(ids)
        assert sorted(logs[i].split for i in ids) == ["train", "val"]
        jobs = rt.queue.recent(kind="ingest", newest_first=False)
        assert [int(j.payload["log_id"]) for j in jobs] == ids and all(j.status == "queued" for j in jobs)
        for job in jobs:  # stored like uploads: under their content hash
            stored = Path(job.payload["path"])
            assert stored.parent == settings.upload_dir and stored.name == f"{job.payload['sha256']}.mcap"
        assert bootstrap_logs(rt) == []  # a buffer with logs is never bootstrapped again
        # Queuing the same bytes again is the same log and the same job.
        again = queue_local_log(rt, Path(jobs[0].payload["path"]))
        assert again[:2] == (ids[0], jobs[0].id)
    finally:
        rt.close()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["worker", "--kinds", "ingest,bogus"], "pwm worker: error: argument --kinds: unknown job kind(s) bogus"),
        (["run", "--port", "99999"], "pwm run: error: argument --port: a port lies in 0..65535, got 99999"),
        (["run", "--port", "eighty"], "pwm run: error: argument --port: not a port number: 'eighty'"),
    ],
)
def test_bad_worker_and_run_arguments_are_one_line_exit_2(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and err.startswith(message) and len(err.strip().splitlines()) == 1
