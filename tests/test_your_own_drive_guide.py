"""docs/your-own-drive.md, run as written: every command of its ``sh`` blocks through the real ``pwm`` CLI in a
subprocess, in a temp folder with its own data folder and SQLite database, on the two drives the guide follows (the
real HDL-64 scans converted to a log, and a simulated drive without labels). A promoted tiny world model stands in
for the one ``make run`` leaves, and SUBSTITUTIONS below shortens what would take minutes; everything else runs
word for word and is checked on its results: exit codes, the short-drive message, the label source, the MCAP."""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
from mcap.reader import make_reader

from tests.api.conftest import Checkpoint, register_model, train_tiny
from tests.conftest import KITTI_DIR

GUIDE = Path(__file__).resolve().parents[1] / "docs" / "your-own-drive.md"
PWM = Path(sys.executable).with_name("pwm")
REAL_SCANS = "../shared/data/kitti-hdl64-22"  # as the guide names them, from the project root

# What the test changes in the guide's commands, and why (the guide's source says the same in an HTML comment).
SUBSTITUTIONS = {
    # An 8 s drive (~80 m) in a 200 m world makes states; a 60 s one in the default 600 m takes minutes to ingest.
    "--duration 60": "--duration 8 --size 200",
    "--steps 200": "--steps 2",  # the tiny model fine-tunes for 2 steps: the command's plumbing, not its quality
    REAL_SCANS: str(KITTI_DIR),  # the test runs in a temp folder, not the project root
}
# Placeholders the guide asks the reader to fill in from an earlier command's output.
VERSION = "VERSION"  # the world-model version `pwm train` printed
# Commands the guide says fail, with their exit code; every other command must exit 0.
EXPECTED_EXIT = {"pwm evaluate --log real.mcap": 2}


@dataclass(frozen=True)
class Command:
    text: str  # as written in the guide

    @property
    def on_real_scans(self) -> bool:
        return "real" in self.text or REAL_SCANS in self.text


def guide_commands(text: str) -> list[Command]:
    """The commands of the guide's ``sh`` blocks, in order, without comments."""
    commands = []
    for block in re.findall(r"^```sh\n(.*?)^```", text, flags=re.MULTILINE | re.DOTALL):
        for line in block.splitlines():
            line = re.sub(r"\s+#.*$", "", line).strip()
            if line and not line.startswith("#"):
                commands.append(Command(line))
    return commands


def substitute(command: str, version: str | None) -> str:
    for written, run in SUBSTITUTIONS.items():
        command = command.replace(written, run)
    if VERSION in command:
        assert version is not None, f"{command!r} needs the version of an earlier `pwm train`"
        command = command.replace(VERSION, version)
    return command


@dataclass(frozen=True)
class Ran:
    command: str
    returncode: int
    stdout: str
    stderr: str


def run_commands(commands: list[Command], cwd: Path, tiny: Checkpoint) -> dict[str, Ran]:
    """Run ``commands`` in ``cwd`` against a fresh data folder holding a promoted tiny model, as a user would:
    each one checked for its exit code before the next. Keyed by the command as the guide writes it."""
    data_dir = cwd / "var"
    env = {
        **os.environ,
        "PWM_DATA_DIR": str(data_dir),
        "PWM_DATABASE_URL": f"sqlite:///{data_dir / 'pwm.db'}",
        "PWM_LOG_LEVEL": "WARNING",
        # The folder's world model is the tiny one: its settings name that preset, as make run's name the base's.
        "PWM_WORLDMODEL__PRESET": "tiny",
        # PyTorch sampling: the ONNX export at load is the inference backend's own tests' business, and slow.
        "PWM_INFERENCE__BACKEND": "pytorch",
    }
    from service.settings import load_settings

    register_model(load_settings(data_dir=data_dir), tiny, promote=True)
    ran: dict[str, Ran] = {}
    version = None
    for command in commands:
        line = substitute(command.text, version)
        words = shlex.split(line)
        assert words[0] == "pwm", f"the guide's sh blocks hold pwm commands only: {command.text!r}"
        if command.text.startswith("pwm evaluate") and "--json" not in words:
            words.append("--json")  # the test reads the label source from the JSON; the text shows the same
        proc = subprocess.run([str(PWM), *words[1:]], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
        expected = EXPECTED_EXIT.get(command.text, 0)
        assert proc.returncode == expected, f"{line}: exit {proc.returncode}, not {expected}\n{proc.stderr[-3000:]}"
        ran[command.text] = Ran(line, proc.returncode, proc.stdout, proc.stderr)
        if words[1] == "train":
            found = re.search(r"^world model (\S+) \(", proc.stdout, flags=re.MULTILINE)
            assert found, proc.stdout
            version = found.group(1)
    return ran


def only(ran: dict[str, Ran], prefix: str) -> Ran:
    [hit] = [r for text, r in ran.items() if text.startswith(prefix)]
    return hit


def mcap_topics(path: Path) -> set[str]:
    with path.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    return {channel.topic for channel in summary.channels.values()}


def assert_predictions(path: Path) -> None:
    topics = mcap_topics(path)
    assert {"/pwm/tf", "/tf", "/pwm/grid/x_past", "/pwm/grid/mean", "/pwm/map/mean"} <= topics, topics


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Checkpoint:
    return train_tiny(tmp_path_factory.mktemp("guide-model"), seed=0)


def test_the_guide_names_its_commands_and_the_test_knows_every_substitution() -> None:
    commands = guide_commands(GUIDE.read_text())
    assert commands, "the guide has no sh block"
    text = "\n".join(c.text for c in commands)
    for written in SUBSTITUTIONS:
        assert written in text, f"the substitution {written!r} matches no command of the guide any more"
    for expected in EXPECTED_EXIT:
        assert expected in [c.text for c in commands], f"{expected!r} is not in the guide any more"
    assert "<!--" in GUIDE.read_text() and "tests/test_your_own_drive_guide.py" in GUIDE.read_text()
    for step in ("pwm inspect", "pwm ingest", "pwm train --init-from current", "pwm evaluate --log", "pwm predict"):
        assert any(c.text.startswith(step) for c in commands), f"the guide lost its `{step}` step"


def test_a_simulated_drive_without_labels_from_log_to_predictions(tmp_path: Path, tiny: Checkpoint) -> None:
    commands = [c for c in guide_commands(GUIDE.read_text()) if not c.on_real_scans]
    ran = run_commands(commands, tmp_path, tiny)
    ingest = only(ran, "pwm ingest own.mcap")
    assert re.search(r"own\.mcap: ok, [1-9]\d* samples", ingest.stdout), ingest.stdout
    assert "labels geometric" in ingest.stdout  # no labeller is promoted in this folder; make run's has one
    result = json.loads(only(ran, "pwm evaluate --log own.mcap").stdout)
    assert result["label_source"] == "geometric" and result["states"] > 0
    assert result["label_warning"] and "geometric" in result["label_warning"]
    assert {"past_only", "nearest_observed"} <= set(result["baselines"])
    assert_predictions(tmp_path / "pred.mcap")


def test_the_real_scans_a_drive_shorter_than_the_geometry(tmp_path: Path, tiny: Checkpoint) -> None:
    if not KITTI_DIR.is_dir() or not any(KITTI_DIR.glob("*.pcd")):
        pytest.skip(f"the real lidar scans are not present at {KITTI_DIR}")
    commands = [c for c in guide_commands(GUIDE.read_text()) if c.on_real_scans]
    ran = run_commands(commands, tmp_path, tiny)
    ingest = only(ran, "pwm ingest real.mcap --topic")
    assert "real.mcap: too_short, 0 samples" in ingest.stdout
    assert "shorter than one sample needs (35 m: past 10 m + future 25 m)" in ingest.stderr
    short = only(ran, "pwm ingest real.mcap --past-m")
    assert re.search(r"real\.mcap: ok, [1-9]\d* samples", short.stdout), short.stdout
    assert list((tmp_path / "short-states").glob("*.npz"))
    refused = only(ran, "pwm evaluate --log real.mcap")
    assert "too short to make one state" in refused.stderr and "35 m" in refused.stderr
    assert_predictions(tmp_path / "real-pred.mcap")
