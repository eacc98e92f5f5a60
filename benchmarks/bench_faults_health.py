"""``/healthz`` and ``/readyz`` during a 200-request sampling burst, per inference setting of the API, in the same run:
the product default (ONNX Runtime, inference threads niced by ``threads.api_niceness``), the same with the sampling
clients niced below the service (a robot's client runs on the robot, not beside the API on its 2 cores), the PyTorch
backend (what the fault benchmark's stack serves with) and, in full mode, PyTorch with inference at the event loop's
priority.

One ``pwm serve`` (SQLite, the shipped base model) per arm, started in turn; each burst is 4 client threads posting
``POST /v1/sample`` (n = 1, 64² state) while one thread polls both probes back to back
(``benchmarks._faults_load.health_burst``). The arms alternate (twice each in full mode) so that a drift of the
shared machine's load hits all of them. Target (issue 31): p99 <= 20 ms.

The backend is compared because ONNX Runtime runs a whole pass in C++ without the interpreter lock, while a PyTorch
pass interleaves hundreds of small operators with Python; measured, the probes came out the same on both
(docs/reliability.md), and the clients' priority made the difference.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import httpx

from benchmarks._console import free_port, pwm_script, stop_pwm
from benchmarks._faults_load import health_burst
from benchmarks._results import record

GRID = 64  # the default grid, the shipped base model's


CLIENT_NICENESS = 10  # the "clients below the service" arm's


@dataclass(frozen=True)
class Arm:
    env: dict[str, str]  # the API's settings, as environment variables over the defaults
    client_niceness: int = 0  # the sampling clients' (benchmarks._faults_load.health_burst)


DEFAULT = "onnxruntime (the default)"
DEFAULT_CLIENTS_NICED = f"onnxruntime (the default), clients niced by {CLIENT_NICENESS}"
PYTORCH = "pytorch"
PYTORCH_LOOP_PRIORITY = "pytorch, inference at the loop's priority"
ARMS: dict[str, Arm] = {
    DEFAULT: Arm({}),
    DEFAULT_CLIENTS_NICED: Arm({}, CLIENT_NICENESS),
    PYTORCH: Arm({"PWM_INFERENCE__BACKEND": "pytorch"}),
    PYTORCH_LOOP_PRIORITY: Arm({"PWM_INFERENCE__BACKEND": "pytorch", "PWM_THREADS__API_NICENESS": "0"}),
}


def _serve(folder: Path, arm: dict[str, str]) -> tuple[subprocess.Popen[bytes], str]:
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PWM_")}
    env.update(PWM_DATA_DIR=str(folder), **arm)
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
    names = [DEFAULT, DEFAULT_CLIENTS_NICED, PYTORCH] if quick else list(ARMS) * 2
    p99: dict[str, list[float]] = {name: [] for name in names}
    with tempfile.TemporaryDirectory(prefix="pwm-health-") as tmp:
        for i, name in enumerate(names):
            folder = Path(tmp) / f"run-{i}"
            folder.mkdir()
            arm = ARMS[name]
            proc, url = _serve(folder, arm.env)
            try:
                burst = health_burst(url, GRID, client_niceness=arm.client_niceness)
            finally:
                stop_pwm(proc)
            worst = max(burst["healthz_p99_ms"], burst["readyz_p99_ms"])
            p99[name].append(worst)
            print(
                f"{name}: /healthz p99 {burst['healthz_p99_ms']:.1f} ms, /readyz p99 "
                f"{burst['readyz_p99_ms']:.1f} ms, p50 {burst['healthz_p50_ms']:.1f} / {burst['readyz_p50_ms']:.1f} ms "
                f"({burst['probes']:.0f} probes, {burst['sample_not_200']:.0f} sampling requests not 200, "
                f"{burst['sample_rps']:.1f} samples/s)",
                flush=True,
            )
    worst = {name: statistics.median(values) for name, values in p99.items()}
    for name, value in worst.items():
        print(f"worst probe p99, {name}: {value:.1f} ms")
    # (figure, its arm, the baseline's name, its arm): each against the arm it differs from by one setting.
    comparisons = [
        ("default (ONNX Runtime)", DEFAULT, "PyTorch backend", PYTORCH),
        (
            f"default, clients niced by {CLIENT_NICENESS}",
            DEFAULT_CLIENTS_NICED,
            "clients at the service's priority",
            DEFAULT,
        ),
        ("PyTorch, inference niced by 10", PYTORCH, "inference at the loop's priority", PYTORCH_LOOP_PRIORITY),
    ]
    for figure, arm, baseline, baseline_arm in comparisons:
        if arm in worst and baseline_arm in worst:  # quick mode runs no PyTorch arm at the loop's priority
            record(
                f"probe p99 during a sampling burst, {figure}",
                worst[arm],
                "ms",
                baseline=f"{baseline} (same run)",
                baseline_value=worst[baseline_arm],
                note="target 20 ms",
            )
