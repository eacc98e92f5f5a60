"""The fault benchmark's arithmetic: when sampling counts as recovered, and the table docs/reliability.md gets
from the recorded figures (the service itself is exercised by ``python -m benchmarks faults``)."""

from __future__ import annotations

from benchmarks._faults_load import Request, Sampler
from benchmarks._faults_report import FaultRow, losses, render
from benchmarks._faults_soak import SoakRecord, record_soak
from benchmarks._results import run_record, take_figures


def test_sampling_recovers_at_the_first_request_after_which_none_failed() -> None:
    sampler = Sampler("http://127.0.0.1:1", 64)
    statuses = [200, 0, 503, 200, 0, 200, 200]
    sampler.requests = [Request(float(t), s, 0.01, None) for t, s in enumerate(statuses)]
    assert sampler.recovered_at(1.0) == 5.0  # the 200 at 3 was followed by another failure
    assert sampler.recovered_at(5.5) == 6.0
    sampler.requests.append(Request(7.0, 0, 0.01, None))
    assert sampler.recovered_at(1.0) is None
    assert [r.start for r in sampler.window(1.0, 3.0)] == [1.0, 2.0, 3.0]


def test_the_reliability_table_has_one_row_per_fault_with_its_figures() -> None:
    take_figures()
    killed = FaultRow("SIGKILL worker during ingestion", times=5, failed=2, sent=40, recover_s=1.25, checks_passed=5)
    broken = FaultRow("corrupt one stored blob", times=1, missed=1, lost=3, duplicated=1, checks_passed=0)
    broken.problems.append("replay check: blob ab12 corrupt")
    killed.record()
    broken.record()
    doc = render(run_record("faults", True, take_figures()))
    rows = [line for line in doc.splitlines() if line.startswith("| ") and not line.startswith("| fault")]
    assert rows == [
        "| SIGKILL worker during ingestion | 5 | 2 of 40 | 1.2 s | 0 | 0 | 5/5 passed |",
        "| corrupt one stored blob | 1 (1 missed) | 0 of 0 | 0.0 s | 3 | 1 "
        "| 0/1 passed: replay check: blob ab12 corrupt |",
    ]
    assert "quick mode" in doc


def test_the_soak_reads_the_rss_slope_and_levels_after_warm_up() -> None:
    # 10 samples an hour apart: the first two (warm-up) grow fast, then 2 MB an hour; files and connections settle.
    record = SoakRecord(
        t_s=[3600.0 * i for i in range(10)],
        rss_mb={"api": [100.0, 300.0, *(400.0 + 2 * i for i in range(8))]},
        anon_mb={"api": [50.0, 200.0, *(250.0 + 0.5 * i for i in range(8))]},  # a quarter of the growth is heap
        open_files=[10, 50, 60, 60, 60, 60, 60, 60, 60, 66],
        connections=[1, 4, 5, 5, 5, 5, 5, 5, 5, 5],
        folder_mb=[0.0, 5.0, 6.0, 6.0, 6.0, 6.0, 6.0, 6.0, 6.0, 9.0],
    )
    figures = record.figures()
    assert abs(figures["api RSS slope MB/h"] - 2.0) < 1e-9
    assert abs(figures["api anonymous memory slope MB/h"] - 0.5) < 1e-9
    assert abs(figures["open files end / after warm-up"] - 1.1) < 1e-9
    assert figures["database connections end / after warm-up"] == 1.0
    assert figures["data folders MB growth"] == 3.0


def test_the_reliability_page_shows_the_soak_against_its_targets() -> None:
    take_figures()
    FaultRow("SIGKILL worker during ingestion", times=1, sent=4, checks_passed=1).record()
    faults = run_record("faults", True, take_figures())
    soaked = SoakRecord(
        t_s=[0.0, 60.0, 120.0, 180.0, 240.0],
        rss_mb={"api": [100.0, 110.0, 110.0, 110.0, 110.0]},
        open_files=[10, 20, 20, 20, 20],
        connections=[2, 4, 4, 4, 4],
        folder_mb=[0.0, 1.0, 1.0, 1.0, 2.0],
    )
    record_soak(soaked, 4.0)
    doc = render(faults, run_record("faults_soak", False, take_figures()))
    soak = doc[doc.index("## Soak") : doc.index("## Findings")]
    assert "(4 minutes; the first 20 % is warm-up)" in soak
    assert "| soak api RSS slope | 0 MB/h | at most 5 MB/h |" in soak
    assert "| soak open files end / after warm-up | 1 ratio | within 10 % of 1 ratio |" in soak
    assert "| soak data folders growth | 1 MB |  |" in soak


def test_the_ci_check_fails_only_on_lost_or_duplicated_data() -> None:
    take_figures()
    FaultRow("SIGKILL worker during ingestion", times=1, sent=4, recover_s=99.0, missed=1).record()
    slow_only = run_record("faults", True, take_figures())
    assert losses(slow_only) == []  # slow recovery and a missed moment depend on the machine: reported, not failed
    FaultRow("restart PostgreSQL during ingestion", times=1, lost=2, duplicated=1).record()
    assert losses(run_record("faults", True, take_figures())) == [
        "restart PostgreSQL during ingestion: 2 samples lost, 1 duplicated"
    ]
