"""The service as deployed, for the fault benchmark: one ``pwm serve`` and two ``pwm worker`` processes (each worker
runs the continual policy), each with a data folder of its own, sharing only a private PostgreSQL and a throw-away
SeaweedFS bucket. A process the benchmark kills is started again under the same name, as a supervisor would.
Where a loop device can be mounted (root), the API's data folder and each worker's world-model checkpoint folder lie
on a filesystem of their own (a sparse ext4 image, ``benchmarks._faults_disk``), for the disk-full faults; each
process's config file and log lie beside the folders, so that a full disk never takes the benchmark's own files.

The settings make a round short on a busy 2-core machine: the tiny preset on 64² grids, a few steps per round,
leases of 10 s (a silent worker loses its job soon), poses from the simulator's odometry (KISS-ICP was most
of an ingestion's CPU), commits of 2 samples (so a kill always falls mid-job) and no where-next map.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import yaml

from benchmarks._console import free_port, pwm_script, stop_pwm
from benchmarks._faults_disk import DiskUnavailable, SmallDisk
from service.settings import Settings, load_settings
from service.settings_small import small_loop_sections
from service.training import world_model_root
from storage.seaweedfs import SeaweedServer

LEASE_S = 10.0  # 3 s leases were lost to heartbeats starved on 2 busy cores: takeovers of live workers
WORKERS = ("worker-1", "worker-2")
GRID = 64
# Room for all a full run writes (sparse: only that is spent). A checkpoint of the shipped base model's size is
# ~110 MB (weights, EMA, optimizer); a round writes two in its run and publishes a third, and every host downloads
# each promoted one.
API_DISK_BYTES = 16 * 2**30  # the API's data folder: upload scratch and the model versions it downloads
WORKER_DISK_BYTES = 32 * 2**30  # a worker's world-model checkpoints: every round's run and version

# What the fault runs add to the small preset (service.settings_small): longer leases, poses from the log, commits of 2
# samples, a quick model poll, no where-next map, PyTorch sampling.
_SECTIONS: dict[str, dict[str, Any]] = {
    "perception": {"odometry": "log"},
    "scheduler": {"lease_s": LEASE_S, "heartbeat_s": 1.0},
    "api": {"model_poll_s": 0.5},
    "replay": {"insert_batch": 2},
    "where_next": {"enabled": False},
    "inference": {"backend": "pytorch"},
}


def stack_settings(folder: Path, database_url: str, s3: SeaweedServer) -> Settings:
    storage = {"url": f"s3://{s3.bucket}/data", **s3.connection()}
    sections = small_loop_sections(**_SECTIONS, storage=storage)
    return load_settings(data_dir=folder, database_url=database_url, **sections)


@dataclass
class Stack:
    """The running processes by name (``api``, ``worker-1``, ``worker-2``), their folders, and the API's URL."""

    root: Path
    database_url: str
    s3: SeaweedServer
    port: int = field(default_factory=free_port)
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    disks: dict[str, SmallDisk] = field(default_factory=dict)  # by process: the small filesystem its data is on
    no_disks: str = ""  # why no small filesystem could be mounted (the disk-full faults are then missed)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def folder(self, name: str) -> Path:
        return self.root / name

    def settings(self, name: str) -> Settings:
        return stack_settings(self.folder(name), self.database_url, self.s3)

    def mount_disks(self) -> None:
        """Before anything is written there: the API's data folder and each worker's world-model checkpoint folder
        (where its checkpoints are written and published) on a small filesystem each; none when one cannot be."""
        wanted = {"api": (self.folder("api"), API_DISK_BYTES)}
        wanted |= {name: (world_model_root(self.settings(name)), WORKER_DISK_BYTES) for name in WORKERS}
        self.root.mkdir(parents=True, exist_ok=True)
        try:
            for name, (path, size) in wanted.items():
                self.disks[name] = SmallDisk(path, size, image=self.root / f"{name}.img").mount()
        except DiskUnavailable as exc:
            self.unmount_disks()
            self.no_disks = str(exc)

    def unmount_disks(self) -> None:
        for disk in self.disks.values():
            disk.unmount()
        self.disks.clear()

    def config(self, name: str) -> tuple[Path, dict[str, str]]:
        """``name``'s config file and environment (the bucket's secret in the environment, as deployed)."""
        self.folder(name).mkdir(parents=True, exist_ok=True)
        data = self.settings(name).model_dump(mode="json")
        storage = data.pop("storage")
        path = self.root / f"{name}.yaml"
        path.write_text(yaml.safe_dump(data))
        env = {k: v for k, v in os.environ.items() if not k.startswith("PWM_")}
        env.update({f"PWM_STORAGE__{k.upper()}": str(v) for k, v in storage.items() if v is not None})
        env["PWM_STORAGE__SECRET_ACCESS_KEY"] = self.s3.secret_access_key
        env["OMP_NUM_THREADS"] = "1"
        return path, env

    def pwm(self, name: str, *args: str, timeout_s: float = 300) -> subprocess.CompletedProcess[str]:
        """A one-off ``pwm`` command with ``name``'s settings (``replay check``, say)."""
        config, env = self.config(name)
        argv = [pwm_script(), "--config", str(config), *args]
        return subprocess.run(argv, env=env, capture_output=True, text=True, timeout=timeout_s)

    def start(self, name: str) -> subprocess.Popen[bytes]:
        config, env = self.config(name)
        if name == "api":
            args = ["serve", "--host", "127.0.0.1", "--port", str(self.port)]
        else:
            args = ["worker", "--name", name]
        out = self.log(name).open("ab")
        proc = subprocess.Popen([pwm_script(), "--config", str(config), *args], env=env, stdout=out, stderr=out)
        self.procs[name] = proc
        return proc

    def kill(self, name: str) -> None:
        """SIGKILL ``name`` and start it again (its supervisor would)."""
        proc = self.procs[name]
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        self.start(name)

    def api_up(self) -> bool:
        try:
            return httpx.get(f"{self.url}/readyz", timeout=2).status_code == 200
        except httpx.TransportError:
            return False

    def log(self, name: str) -> Path:
        return self.root / f"{name}.log"

    def log_tail(self, name: str, chars: int = 3000) -> str:
        return self.log(name).read_text(errors="replace")[-chars:]

    def stop(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGCONT)  # a paused worker cannot stop on SIGTERM
        for proc in self.procs.values():
            stop_pwm(proc, timeout_s=20)
        self.unmount_disks()


def post_log(url: str, log: Path) -> httpx.Response:
    """POST the log as a raw body; the answer as it came."""
    return httpx.post(
        f"{url}/v1/logs", content=log.read_bytes(), headers={"Content-Type": "application/x-mcap"}, timeout=120
    )


def upload(url: str, log: Path) -> dict[str, Any]:
    """POST the log; its answer (202: log id, job id, sha256)."""
    answer = post_log(url, log)
    if answer.status_code != 202:
        print(f"upload of {log.name} refused: {answer.status_code} {answer.text[:300]}", file=sys.stderr)
    answer.raise_for_status()
    body: dict[str, Any] = answer.json()
    return body
