"""``/healthz`` and ``/readyz`` during a 200-request sampling burst, with the API's inference threads at the event
loop's priority (``threads.api_niceness`` 0, the baseline) and below it (the default), in the same run.

One ``pwm serve`` (SQLite, the shipped base model, the PyTorch backend so that no ONNX export runs first) per
setting, started in turn; each burst is 4 client threads posting ``POST /v1/sample`` (n = 1, 64² state) while one
thread polls both probes back to back (``benchmarks._faults_load.health_burst``). The settings alternate (0, 10,
0, 10 in full mode) so that a drift of the shared machine's load hits both. Target (issue 31): p99 <= 20 ms.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import httpx

from benchmarks._console import free_port, pwm_script, stop_pwm
from benchmarks._faults_load import health_burst
from benchmarks._results import record

GRID = 64  # the default grid, the shipped base model's


def _serve(folder: Path, niceness: int) -> tuple[subprocess.Popen[bytes], str]:
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PWM_")}
    env.update(
        PWM_DATA_DIR=str(folder),
        PWM_INFERENCE__BACKEND="pytorch",
        PWM_THREADS__API_NICENESS=str(niceness),
    )
    log = (folder / "serve.log").open("wb")
    argv = [pwm_script(), "serve", "--host", "127.0.0.1", "--port", str(port)]
    proc = subprocess.Popen(argv, env=env, stdout=log, stderr=log)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"pwm serve exited: {(folder / 'serve.log').read_text()[-1500:]}")
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return proc, url
        except httpx.TransportError:
            pass
        time.sleep(0.5)
    stop_pwm(proc)
    raise SystemExit("pwm serve did not become ready in 180 s")


def main(quick: bool) -> None:
    order = [0, 10] if quick else [0, 10, 0, 10]
    p99: dict[int, list[float]] = {0: [], 10: []}
    with tempfile.TemporaryDirectory(prefix="pwm-health-") as tmp:
        for i, niceness in enumerate(order):
            folder = Path(tmp) / f"run-{i}"
            folder.mkdir()
            proc, url = _serve(folder, niceness)
            try:
                burst = health_burst(url, GRID)
            finally:
                stop_pwm(proc)
            worst = max(burst["healthz_p99_ms"], burst["readyz_p99_ms"])
            p99[niceness].append(worst)
            print(
                f"niceness {niceness:>2}: /healthz p99 {burst['healthz_p99_ms']:.1f} ms, /readyz p99 "
                f"{burst['readyz_p99_ms']:.1f} ms, p50 {burst['healthz_p50_ms']:.1f} / {burst['readyz_p50_ms']:.1f} ms "
                f"({burst['probes']:.0f} probes, {burst['sample_not_200']:.0f} sampling requests not 200)",
                flush=True,
            )
    before, after = statistics.median(p99[0]), statistics.median(p99[10])
    print(f"worst probe p99: {after:.1f} ms with inference niced by 10, {before:.1f} ms at the loop's priority")
    record(
        "probe p99 during a sampling burst, inference niced by 10",
        after,
        "ms",
        baseline="inference at the loop's priority (same run)",
        baseline_value=before,
        note="target 20 ms",
    )
