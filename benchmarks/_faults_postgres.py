"""A private PostgreSQL for the fault benchmark: its own cluster (``initdb``) on a free port, run by ``pg_ctl`` as an
unprivileged user, so that restarting it (a fault) disturbs no other database on the machine.

``initdb`` refuses to run as root; when the benchmark runs as root, the cluster belongs to a system user made for it
(``pwmfault``, created with ``useradd -r`` if missing) and every ``pg_ctl`` call runs as that user.
"""

from __future__ import annotations

import glob
import os
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from benchmarks._console import free_port

USER = "pwmfault"


def postgres_bin() -> Path:
    """The newest ``/usr/lib/postgresql/*/bin`` holding ``initdb`` (else the folder of one on PATH)."""
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=lambda p: int(Path(p).parts[-3]))
    if found:
        return Path(found[-1]).parent
    on_path = shutil.which("initdb")
    if on_path is None:
        raise SystemExit("the fault benchmark needs PostgreSQL's initdb and pg_ctl (apt-get install postgresql)")
    return Path(on_path).parent


def _ensure_user() -> None:
    if subprocess.run(["id", "-u", USER], capture_output=True).returncode != 0:
        subprocess.run(["useradd", "-r", "-M", "-s", "/usr/sbin/nologin", USER], check=True)


def _as_owner(argv: list[str]) -> list[str]:
    """``argv`` run as the cluster's owner: this user, or ``USER`` when this is root (initdb refuses root)."""
    if os.geteuid() != 0:
        return argv
    _ensure_user()
    return ["runuser", "-u", USER, "--", *argv]


def _chown(path: Path) -> None:
    if os.geteuid() == 0:
        _ensure_user()
        shutil.chown(path, USER, USER)


@dataclass
class PrivatePostgres:
    """One cluster in ``folder``, listening on 127.0.0.1:``port`` with trust authentication, database ``pwm``."""

    folder: Path
    port: int

    @property
    def url(self) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/pwm"

    @property
    def _data(self) -> Path:
        return self.folder / "cluster"

    def _pg_ctl(self, *args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
        log = self.folder / "postgres.log"
        argv = [str(postgres_bin() / "pg_ctl"), "-D", str(self._data), "-l", str(log), "-w", "-t", "60", *args]
        return subprocess.run(_as_owner(argv), capture_output=True, text=True, check=check)

    def start(self) -> None:
        self._pg_ctl("start", "-o", f"-p {self.port} -k {self.folder} -c listen_addresses=127.0.0.1")

    def restart(self) -> None:
        """``pg_ctl restart -m fast``: every connection is cut, in-flight transactions roll back."""
        self._pg_ctl("restart", "-m", "fast", "-o", f"-p {self.port} -k {self.folder} -c listen_addresses=127.0.0.1")

    def stop(self) -> None:
        self._pg_ctl("stop", "-m", "fast", check=False)


def start_private_postgres(folder: Path) -> PrivatePostgres:
    """``initdb`` a fresh cluster in ``folder`` (trust auth, superuser ``postgres``), start it, create ``pwm``."""
    folder.mkdir(parents=True, exist_ok=True)
    _chown(folder)
    server = PrivatePostgres(folder, free_port())
    initdb = [str(postgres_bin() / "initdb"), "-D", str(server._data), "-U", "postgres", "-A", "trust", "-E", "UTF8"]
    subprocess.run(_as_owner([*initdb, "--no-sync"]), capture_output=True, text=True, check=True)
    server.start()
    createdb = [str(postgres_bin() / "createdb"), "-h", "127.0.0.1", "-p", str(server.port), "-U", "postgres", "pwm"]
    deadline = time.monotonic() + 30
    while subprocess.run(createdb, capture_output=True).returncode != 0:
        if time.monotonic() > deadline:
            server.stop()
            raise SystemExit(f"the private PostgreSQL did not accept connections; see {folder / 'postgres.log'}")
        time.sleep(0.5)
    return server
