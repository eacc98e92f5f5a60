"""The soak's figures read trends and levels, not the instant the run ended at: a worker's sawtooth RSS and open
files that swing with what a job has open (``benchmarks._faults_soak``), and the raw series kept beside them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from benchmarks._faults_soak import SoakRecord
from benchmarks._slopes import theil_sen_slope, window_minima

EVERY_S = 10.0
SAMPLES = 180  # a 30-minute soak sampled every 10 s


def _sawtooth(trend_mb_h: float, period: int, ends_on_tooth: bool) -> list[float]:
    """RSS that climbs 80 MB through each round and drops back after it, over a slow trend."""
    t_h = np.arange(SAMPLES) * EVERY_S / 3600
    phase = (np.arange(SAMPLES) + (0 if ends_on_tooth else period // 2 + 1)) % period
    return list(500 + trend_mb_h * t_h + 80 * phase / (period - 1))


def _record(rss: list[float], files: list[int]) -> SoakRecord:
    return SoakRecord(
        t_s=[EVERY_S * i for i in range(SAMPLES)],
        rss_mb={"worker-1": rss},
        open_files=files,
        connections=[5] * SAMPLES,
        folder_mb=[0.0] * SAMPLES,
    )


def test_a_sawtooth_does_not_decide_the_rss_slope() -> None:
    start = int(SAMPLES * 0.2)
    t_h = np.arange(SAMPLES)[start:] * EVERY_S / 3600
    for ends_on_tooth in (True, False):
        rss = _sawtooth(2.0, period=12, ends_on_tooth=ends_on_tooth)  # a round every 2 minutes
        slope = _record(rss, [50] * SAMPLES).figures()["worker-1 RSS slope MB/h"]
        assert abs(slope - 2.0) < 1.0, (ends_on_tooth, slope)
        least_squares = float(np.polyfit(t_h, rss[start:], 1)[0])
        assert abs(least_squares - 2.0) > 5.0  # what the old line made of the same samples


def test_a_real_rss_growth_is_still_read_through_the_sawtooth() -> None:
    slope = _record(_sawtooth(60.0, period=12, ends_on_tooth=False), [50] * SAMPLES).figures()
    assert abs(slope["worker-1 RSS slope MB/h"] - 60.0) < 5.0


def test_open_files_are_read_as_levels_not_as_the_last_instant() -> None:
    swinging = [40 if i % 2 else 80 for i in range(SAMPLES)]  # ends on 40, starts after warm-up on 80
    swinging[-1] = 40
    assert swinging[int(SAMPLES * 0.2)] == 80  # the old reading: 40 / mean(80, 40, 80) = 0.6
    assert _record(_sawtooth(0.0, 12, True), swinging).figures()["open files end / after warm-up"] == 1.0
    leaking = [50 + i // 4 for i in range(SAMPLES)]  # one more file every 40 s
    ratio = _record(_sawtooth(0.0, 12, True), leaking).figures()["open files end / after warm-up"]
    assert 1.45 < ratio < 1.55  # about 92 open at the end against 61 just after warm-up


def test_each_process_has_its_own_open_files_level_beside_the_sum() -> None:
    # Two workers, each level at 25 in a job and 16 between jobs, out of phase at the end: the sum's level drops,
    # each process's stays; a third process that leaks is seen on its own.
    steady = [25] * SAMPLES
    between = [25] * (SAMPLES - 20) + [16] * 20
    leaking = [16 + i // 10 for i in range(SAMPLES)]
    record = _record(_sawtooth(0.0, 12, True), [a + b for a, b in zip(steady, between, strict=True)])
    record.open_files_by_process = {"worker-1": steady, "worker-2": between, "api": leaking}
    figures = record.figures()
    assert figures["worker-1 open files end / after warm-up"] == 1.0
    assert figures["worker-2 open files end / after warm-up"] == 16 / 25
    assert figures["api open files end / after warm-up"] > 1.1
    assert figures["open files end / after warm-up"] == 41 / 50  # the sum, as before


def test_the_raw_series_are_kept_and_give_the_same_figures(tmp_path: Path) -> None:
    record = _record(_sawtooth(2.0, 12, True), [40 if i % 3 else 70 for i in range(SAMPLES)])
    record.write_series(tmp_path / "series" / "soak.json")
    again = SoakRecord.read_series(tmp_path / "series" / "soak.json")
    assert again == record and again.figures() == record.figures()


def test_the_theil_sen_slope_ignores_outliers_and_window_minima_find_the_troughs() -> None:
    y = [2.0 * x for x in range(20)]
    y[3], y[11] = 500.0, -300.0
    assert theil_sen_slope(range(20), y) == 2.0
    assert np.isnan(theil_sen_slope([1.0, 1.0], [0.0, 5.0]))
    t, lows = window_minima(range(9), [5, 1, 7, 6, 2, 8, 9, 3, 4], 3)
    assert (t, lows) == ([1.0, 4.0, 7.0], [1.0, 2.0, 3.0])


def test_a_process_that_exits_mid_soak_keeps_its_figures_until_then_and_the_others_theirs() -> None:
    # A worker that died at minute 46 of a soak made every figure fail at the end (its series was shorter than the
    # time axis): now it holds NaN from then on, and each figure reads the samples there are.
    rss = _sawtooth(2.0, period=12, ends_on_tooth=False)
    died = SAMPLES * 3 // 4
    record = SoakRecord(
        t_s=[EVERY_S * i for i in range(SAMPLES)],
        rss_mb={"worker-1": rss, "worker-2": rss[:died] + [float("nan")] * (SAMPLES - died)},
        anon_mb={"worker-2": [300.0] * died + [float("nan")] * (SAMPLES - died)},
        open_files=[40] * SAMPLES,
        open_files_by_process={"worker-2": [25.0] * died + [float("nan")] * (SAMPLES - died)},
        connections=[5] * SAMPLES,
        folder_mb=[0.0] * SAMPLES,
    )
    figures = record.figures()
    assert abs(figures["worker-1 RSS slope MB/h"] - 2.0) < 1.0
    assert abs(figures["worker-2 RSS slope MB/h"] - 2.0) < 1.5  # from its own samples, until it stopped
    assert figures["worker-2 anonymous memory slope MB/h"] == 0.0
    assert np.isnan(figures["worker-2 open files end / after warm-up"])  # no level at the end: it had stopped
    assert record.exited() == {"worker-2": EVERY_S * (died - 1) / 60}
