"""LoopStats: fixed-bin histograms give the percentiles of known data to one bin."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pneuservo.daemon.stats import Histogram, LoopStats

US = 1000  # ns


def test_percentiles_of_1_to_1000_us():
    h = Histogram(0, 2_000_000, US)
    for v in range(1, 1001):
        h.record(v * US)
    s = h.summary()
    assert s["n"] == 1000
    assert s["p50"] == pytest.approx(501e-6)  # 500 us lies in [500, 501) us: the bin's upper edge
    assert s["p99"] == pytest.approx(991e-6)
    assert s["p99.9"] == pytest.approx(1000e-6)  # capped at the exact max
    assert s["max"] == pytest.approx(1000e-6) and s["min"] == pytest.approx(1e-6)
    assert s["mean"] == pytest.approx(500.5e-6)
    assert h.quantile(0.5) == 501 * US


def test_overflow_and_underflow_report_the_exact_extremes():
    h = Histogram(-1_000_000, 1_000_000, US)
    for v in [-5_000_000] + [0] * 998 + [7_654_321]:
        h.record(v)
    s = h.summary()
    assert s["overflow"] == 1
    assert s["max"] == pytest.approx(7.654321e-3)
    assert s["min"] == pytest.approx(-5e-3)
    assert s["p50"] == pytest.approx(1e-6)
    assert h.quantile(1.0) == 7_654_321
    assert h.quantile(0.0005) == -5_000_000


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(min_value=0, max_value=1_999_999), min_size=1, max_size=400),
       st.sampled_from([0.5, 0.9, 0.99, 0.999]))
def test_quantile_is_within_one_bin_of_numpy(values, q):
    h = Histogram(0, 2_000_000, US)
    for v in values:
        h.record(v)
    exact = int(np.sort(values)[max(1, int(np.ceil(q * len(values)))) - 1])  # the inverted-CDF quantile
    got = h.quantile(q)
    assert exact <= got <= exact + US
    assert got <= max(values)


def test_loop_stats_record_summary_reset():
    st_ = LoopStats(0.001)
    wake = 0
    for k in range(100):
        wake += 1_000_000 + (5 * US if k % 10 == 0 else 0)
        st_.record(wake, 20 * US, 10 * US, 30 * US, 5 * US, 2 * US, 1 * US, 0, overrun=(k == 50), missed=2 * (k == 50))
    s = st_.summary()
    assert s["cycles"] == 100 and s["overruns"] == 1 and s["missed"] == 2
    assert s["overrun_rate"] == pytest.approx(0.01)
    assert s["wake_latency"]["p50"] == pytest.approx(20e-6)  # bin edge 21 us, capped at the exact max
    assert s["phases"]["control"]["max"] == pytest.approx(30e-6)
    assert s["cycle"]["max"] == pytest.approx(48e-6)
    # jitter: 98 periods recorded (not the first, not the overrun's), ten of them 5 us long
    assert s["jitter"]["n"] == 98 and s["jitter"]["max"] == pytest.approx(5e-6)
    assert s["jitter"]["p50"] == pytest.approx(1e-6)  # 0 lies in the bin [0, 1) us
    brief = st_.brief()
    assert brief["overruns"] == 1 and brief["wake_max"] == pytest.approx(20e-6)
    st_.reset()
    assert st_.summary()["cycles"] == 0 and st_.wake_latency.n == 0
    assert sum(st_.wake_latency.counts) == 0


def test_bad_histogram_shape():
    with pytest.raises(ValueError):
        Histogram(0, 1500, 1000)


def test_write_latency_sleep_latency_and_cycles_without_a_sleep():
    st_ = LoopStats(0.001)
    for k in range(10):
        st_.record(k * 1_000_000, 2 * US, 10 * US, 30 * US, 5 * US, 0, 0, 0, False, 0,
                   sleep_latency=-1 if k == 3 else 50 * US)
    s = st_.summary()
    assert s["write_latency"]["max"] == pytest.approx(47e-6)  # wake latency + read + control + write
    assert s["sleep_latency"]["n"] == 9 and s["no_sleep"] == 1
    assert s["sleep_latency"]["p50"] == pytest.approx(50e-6)


def test_a_reader_attached_to_shared_stats_sees_what_the_loop_records():
    writer = LoopStats.create(0.001, shared=True)
    try:
        reader = LoopStats.attach(writer.name)
        for k in range(1000):
            writer.record(k * 1_000_000, (k % 100) * US, 10 * US, 20 * US, 5 * US, 0, 0, 0, k == 7, 0, 3 * US)
        assert reader.summary() == writer.summary()
        assert reader.brief()["overruns"] == 1 and reader.brief()["wake_p99"] == pytest.approx(99e-6)
    finally:
        writer.close()
    assert writer.summary()["cycles"] == 1000  # the creator keeps its figures after the unlink
    assert reader.cycles == 1000  # the reader's mapping outlives the unlink
    with pytest.raises(FileNotFoundError):
        LoopStats.attach(writer.name)



def test_the_cycle_total_includes_the_records_own_time():
    s = LoopStats(1e-3)
    s.record(1_000_000, 5 * US, 40 * US, 20 * US, 10 * US, 5 * US, 2 * US, 1 * US, False, 0, 3 * US, 4 * US)
    assert s.cycle.max == 82 * US  # the six phases (78 us) and the last record's 4 us
    assert s.write_latency.max == 75 * US  # the deadline to the write: no record in it
