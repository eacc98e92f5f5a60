"""The where-next benchmark's own parts that its run does not check by itself: a candidate's scan is exactly the
drive's first seconds (the official MCAP reader reads it back, with the world's attachment and metadata), and the
acceptance check on its curves."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from benchmarks._where_next_data import cut_log
from benchmarks.bench_where_next import acceptance
from sim.log import SimConfig, simulate_log


def _times(path: Path) -> list[int]:
    with path.open("rb") as f:
        return [m.log_time for _, _, m in make_reader(f).iter_messages(log_time_order=True)]


def test_a_scan_is_the_drives_first_seconds_with_its_world(tmp_path: Path) -> None:
    drive = tmp_path / "drive.mcap"
    simulate_log(drive, SimConfig(seed=3, world="grid", duration_s=3.0, beams=8, columns=360, size_m=200.0))
    scan = cut_log(drive, tmp_path / "scan.mcap", 1.0)
    whole, head = _times(drive), _times(scan)
    assert 0 < len(head) < len(whole)
    assert head == [t for t in whole if t - whole[0] <= 1_000_000_000]
    with drive.open("rb") as a, scan.open("rb") as b:
        ra, rb = make_reader(a), make_reader(b)
        assert [(x.name, x.data) for x in ra.iter_attachments()] == [(x.name, x.data) for x in rb.iter_attachments()]
        assert [(x.name, x.metadata) for x in ra.iter_metadata()] == [(x.name, x.metadata) for x in rb.iter_metadata()]


def test_acceptance_counts_drives_to_the_random_final_or_the_gap() -> None:
    rand = np.array([[50.0, 52, 54, 56, 58, 60], [50, 51, 55, 57, 59, 60]])
    fast = np.array([[50.0, 58, 61, 61, 62, 62], [50, 57, 60, 61, 62, 63]])
    check = acceptance(fast, rand)
    assert check.target == 60.0 and check.match == 2 and check.share == 0.4 and check.passed
    same = acceptance(rand, rand)
    assert same.match == 5 and same.mean_gap == 0.0 and not same.passed
    # A random arm that never rose above its start gives no target to reach: the start itself does not count.
    flat = np.full((2, 6), 50.0)
    assert acceptance(flat, flat).match is None and not acceptance(flat, flat).passed
    assert acceptance(flat + np.array([0.0, 4, 4, 4, 4, 4]), flat).passed  # 4 points higher at equal drives
