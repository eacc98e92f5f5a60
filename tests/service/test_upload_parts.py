"""Issue 17, item 4: a ``.part`` file left by a killed upload is removed on start and by ``pwm replay vacuum``,
``pwm replay check`` reports it, and a concurrent upload's (younger than the grace period) is never touched."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from cli import main
from service.runtime import open_runtime
from service.settings import load_settings
from service.upload_parts import incoming_dir, stale_parts, sweep_stale_parts

HOUR = 3600.0

# A real upload through UploadStore.receive whose client stalls after 64 KiB: the process is then SIGKILLed,
# which no ``except`` sees, so the ``.part`` stays behind as it did in the issue.
_STALLED_UPLOAD = textwrap.dedent(
    """
    import asyncio, sys
    from pathlib import Path
    from service.uploads import UploadStore

    async def chunks():
        yield b"\\x89MCAP0\\r\\n" + bytes(65536)
        print("streaming", flush=True)
        await asyncio.sleep(3600)

    asyncio.run(UploadStore(Path(sys.argv[1]), max_bytes=2**30).receive(chunks(), "drive.mcap"))
    """
)


def _killed_upload(upload_dir: Path) -> Path:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    child = subprocess.Popen(
        [sys.executable, "-c", _STALLED_UPLOAD, str(upload_dir)], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "streaming"
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
    (part,) = incoming_dir(upload_dir).glob("*.part")
    return part


def _part(upload_dir: Path, name: str, size: int, age_s: float) -> Path:
    path = incoming_dir(upload_dir) / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"\0" * size)
    then = time.time() - age_s
    os.utime(path, (then, then))
    return path


def test_only_parts_older_than_the_grace_period_are_stale(tmp_path: Path) -> None:
    old = _part(tmp_path, "a.part", 100, 2 * HOUR)
    fresh = _part(tmp_path, "b.part", 50, 60.0)  # a concurrent upload's
    other = _part(tmp_path, "notes.txt", 10, 2 * HOUR)  # not an upload file
    found = stale_parts(tmp_path, HOUR)
    assert [p.name for p in found.parts] == ["a.part"] and found.stale_bytes == 100
    swept = sweep_stale_parts(tmp_path, HOUR)
    assert (swept.removed, swept.removed_bytes) == (1, 100)
    assert not old.exists() and fresh.exists() and other.exists()
    assert sweep_stale_parts(tmp_path / "missing", HOUR).removed == 0


def test_a_killed_uploads_part_is_gone_after_restart(data_dir: Path) -> None:
    settings = load_settings(data_dir=data_dir)
    part = _killed_upload(settings.upload_dir)
    assert part.stat().st_size == 8 + 65536
    with open_runtime(settings):  # just killed: it could be an upload in progress, so it stays
        pass
    assert part.exists()
    then = time.time() - settings.upload_part_grace_s - 60
    os.utime(part, (then, then))
    with open_runtime(settings):  # a restart past the grace period
        pass
    assert not part.exists()


def _pwm(capsys: pytest.CaptureFixture[str], data_dir: Path, *args: str) -> tuple[int, str]:
    code = main(["--data-dir", str(data_dir), *args])
    return code, capsys.readouterr().out


def test_replay_check_reports_and_vacuum_removes_stale_parts(
    data_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    upload_dir = load_settings(data_dir=data_dir).upload_dir
    code, out = _pwm(capsys, data_dir, "replay", "check")
    assert code == 0 and "0 stale upload files" in out
    old = _part(upload_dir, "old.part", 3 * 2**20, 2 * HOUR)
    fresh = _part(upload_dir, "fresh.part", 1000, 10.0)
    code, out = _pwm(capsys, data_dir, "replay", "check")
    assert code == 0 and out.startswith("ok:") and "1 stale upload files (3.0 MiB)" in out
    code, out = _pwm(capsys, data_dir, "replay", "check", "--json")
    (stale,) = json.loads(out)["stale_uploads"]
    assert stale["name"] == "old.part" and stale["size_bytes"] == 3 * 2**20 and stale["age_s"] >= 2 * HOUR
    code, out = _pwm(capsys, data_dir, "replay", "vacuum", "--json")
    result = json.loads(out)
    assert code == 0 and (result["stale_uploads_removed"], result["stale_upload_bytes"]) == (1, 3 * 2**20)
    assert not old.exists() and fresh.exists()
