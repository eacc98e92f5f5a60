"""Hosts without a shared disk: two ``pwm serve`` replicas and two ``pwm worker`` processes, each with a data folder
of its own, sharing nothing but a fresh PostgreSQL database and the session's SeaweedFS bucket.

An upload to replica A is one log and one ingestion (a re-upload to B finds it); the worker that claims it is killed
mid-ingestion and the other takes the job over once its lease expires, finishes it from the bucket's blobs and runs
the round whose model it promotes; replica B, which never saw a byte of it on disk, downloads that version from the
bucket and serves it (``/readyz`` and the sampling answer name it)."""

from __future__ import annotations

import os
import signal
import subprocess
from collections.abc import Sequence
from pathlib import Path

import httpx
import numpy as np
import yaml
from sqlalchemy import func, select

from api.npy import encode_b64_npy
from perception.grid import N_CHANNELS, UNSEEN_ROAD, Channel
from replay.schema import JobRow, LogRow, SampleRow
from service.runtime import Runtime, get_store, open_runtime
from service.settings import Settings
from storage.seaweedfs import SeaweedServer
from tests.api.conftest import free_port
from tests.service.conftest import PWM, REPO, SimLogs, loop_settings, wait_for


def _host_settings(folder: Path, pg_url: str, s3_url: str, server: SeaweedServer) -> Settings:
    storage = {
        "url": s3_url,
        "endpoint_url": server.endpoint_url,
        "access_key_id": server.access_key_id,
        "secret_access_key": server.secret_access_key,
        "region": server.region,
    }
    # Poses from the simulator's odometry (KISS-ICP has its own tests; here it was most of the ingestion's CPU);
    # commits of 2 samples, so the first lands early and the kill below always falls mid-job; no where-next map
    # after the promotion (its job has its own tests, and the survivor would run it before going idle); replicas
    # serve through PyTorch (the ONNX export, 18 s of a replica's CPU here, has its own tests: tests/api).
    return loop_settings(
        folder,
        pg_url,
        api={"model_poll_s": 0.2},
        storage=storage,
        scheduler={"lease_s": 2.0, "heartbeat_s": 0.3, "poll_s": 0.1},
        perception={"odometry": "log"},
        replay={"insert_batch": 2},
        where_next={"enabled": False},
        inference={"backend": "pytorch"},
    )


def _spawn(
    settings: Settings, folder: Path, *args: str, launcher: Sequence[str] = (str(PWM),)
) -> subprocess.Popen[bytes]:
    """A pwm process of one "host": its own data folder and config file; the bucket's secret in its environment
    (a config file dump masks it). ``launcher`` runs pwm (``torchrun ... pwm``)."""
    folder.mkdir(parents=True, exist_ok=True)
    data = settings.model_dump(mode="json")
    storage = data.pop("storage")
    config = folder / "pwm.yaml"
    config.write_text(yaml.safe_dump(data))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    env.update({f"PWM_STORAGE__{k.upper()}": str(v) for k, v in storage.items() if v is not None})
    assert settings.storage.secret_access_key is not None
    env["PWM_STORAGE__SECRET_ACCESS_KEY"] = settings.storage.secret_access_key.get_secret_value()
    out = (folder / "pwm.log").open("ab")
    return subprocess.Popen([*launcher, "--config", str(config), *args], env=env, stdout=out, stderr=out)


def _serve(settings: Settings, folder: Path) -> tuple[subprocess.Popen[bytes], str]:
    """A ``pwm serve`` started (not waited for: replicas start side by side, see ``_wait_up``) and its URL."""
    port = free_port()
    proc = _spawn(settings, folder, "serve", "--host", "127.0.0.1", "--port", str(port))
    return proc, f"http://127.0.0.1:{port}"


def _wait_up(proc: subprocess.Popen[bytes], url: str, folder: Path) -> None:
    def up() -> bool:
        assert proc.poll() is None, (folder / "pwm.log").read_text()[-3000:]
        try:
            return httpx.get(f"{url}/healthz", timeout=2).status_code == 200
        except httpx.TransportError:
            return False

    wait_for(up, 90, f"pwm serve in {folder.name}")


def _upload(url: str, log: Path) -> dict[str, object]:
    answer = httpx.post(
        f"{url}/v1/logs", content=log.read_bytes(), headers={"Content-Type": "application/x-mcap"}, timeout=60
    )
    assert answer.status_code == 202, answer.text
    body: dict[str, object] = answer.json()
    return body


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_two_replicas_and_two_workers_share_only_postgres_and_the_bucket(
    sim_logs: SimLogs, tmp_path: Path, pg_url: str, s3_url: str, seaweedfs: SeaweedServer
) -> None:
    hosts = {name: tmp_path / name for name in ("api-a", "api-b", "worker-1", "worker-2")}
    settings = {name: _host_settings(folder, pg_url, s3_url, seaweedfs) for name, folder in hosts.items()}
    observer = _host_settings(tmp_path / "observer", pg_url, s3_url, seaweedfs)
    procs: list[subprocess.Popen[bytes]] = []
    rt: Runtime | None = None
    try:
        # The replicas and the doomed worker start side by side (start-ups were most of this test's wall time; the
        # migrations they race to run are serialised by PostgreSQL's advisory lock); the worker idles until the
        # first upload queues its job.
        replica_a, url_a = _serve(settings["api-a"], hosts["api-a"])
        replica_b, url_b = _serve(settings["api-b"], hosts["api-b"])
        doomed = _spawn(settings["worker-1"], hosts["worker-1"], "worker", "--name", "doomed")
        procs += [replica_a, replica_b, doomed]
        rt = open_runtime(observer, with_buffer=False)
        _wait_up(replica_a, url_a, hosts["api-a"])
        _wait_up(replica_b, url_b, hosts["api-b"])
        first = _upload(url_a, sim_logs.train[2])
        job_id = int(str(first["job_id"]))

        def samples() -> int:
            assert rt is not None
            with rt.factory() as session:
                query = select(func.count()).select_from(SampleRow).where(SampleRow.log_id == first["log_id"])
                return int(session.scalar(query) or 0)

        # Killed at its first committed samples (commits of 2: always mid-job), before the other uploads, so that
        # nothing it does can race them.
        wait_for(lambda: samples() > 0, 180, "the first committed samples")
        doomed.send_signal(signal.SIGKILL)
        doomed.wait()
        orphan = rt.queue.get(job_id)
        assert orphan.status == "running" and orphan.worker == "doomed"  # orphaned under its lease
        assert (hosts["worker-1"] / "uploads" / f"{first['sha256']}.mcap").is_file()  # fetched from the bucket

        _upload(url_b, sim_logs.val[0])
        again = _upload(url_b, sim_logs.train[2])
        assert again["duplicate"] is True and (again["log_id"], again["job_id"]) == (first["log_id"], first["job_id"])
        # The replica kept no copy: the log is in the bucket only.
        assert not any((hosts["api-a"] / "uploads").glob("*.mcap"))
        assert get_store(observer).child("uploads").exists(f"{first['sha256']}.mcap")

        survivor = _spawn(settings["worker-2"], hosts["worker-2"], "worker", "--name", "survivor", "--until-idle")
        procs.append(survivor)
        assert survivor.wait(timeout=400) == 0, (hosts["worker-2"] / "pwm.log").read_text()[-3000:]

        with rt.factory() as session:
            logs = list(session.scalars(select(LogRow)))
            ingests = list(session.scalars(select(JobRow).where(JobRow.kind == "ingest")))
            per_frame = (
                select(SampleRow.log_id, SampleRow.frame_index, func.count().label("n"))
                .group_by(SampleRow.log_id, SampleRow.frame_index)
                .subquery()
            )
            duplicates = session.scalar(select(func.count()).select_from(per_frame).where(per_frame.c.n > 1))
        assert len(logs) == 2 and len(ingests) == 2 and all(j.status == "done" for j in ingests)
        taken_over = next(j for j in ingests if j.id == first["job_id"])
        assert taken_over.attempts == 2 and taken_over.worker == "survivor" and duplicates == 0
        promoted = rt.registry.current("world-model", local=False)
        assert promoted is not None and promoted.status == "promoted"
        assert Path(promoted.path).is_relative_to(hosts["worker-2"])

        def served() -> str | None:
            ready = httpx.get(f"{url_b}/readyz", timeout=5)
            return str(ready.json()["model_version"]) if ready.status_code == 200 else None

        assert wait_for(served, 60, "replica B serving the promoted model") == promoted.version
        assert (hosts["api-b"] / "checkpoints" / "world-model" / promoted.version / "ema.safetensors").is_file()
        size = observer.perception.grid_size
        state = np.zeros((N_CHANNELS, size, size), dtype=np.float32)
        state[Channel.ROAD] = UNSEEN_ROAD
        answer = httpx.post(f"{url_b}/v1/sample", json={"state": encode_b64_npy(state), "n": 1, "seed": 0}, timeout=60)
        assert answer.status_code == 200, answer.text
        assert answer.json()["model_version"] == promoted.version
    finally:
        for proc in procs:
            _stop(proc)
        if rt is not None:
            rt.close()
