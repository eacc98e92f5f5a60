"""Where the benchmarks that drive pwm as a user would find the ``pwm`` console script."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path


def pwm_script() -> str:
    """The ``pwm`` script beside this interpreter (the venv's), else the one on PATH; a benchmark that needs it
    stops with one line when neither exists."""
    beside = Path(sys.executable).with_name("pwm")
    found = str(beside) if beside.exists() else shutil.which("pwm")
    if found is None:
        raise SystemExit("this benchmark runs the pwm console script, which is not installed (make install)")
    return found
