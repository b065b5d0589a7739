"""PeriodAnalyzer on synthetic frame streams with hand-computed statistics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bevhil.reports.periods import (
    ESTIMATE_PERIODS,
    HIST_LINEAR_US,
    HIST_SUB_BINS,
    PeriodAnalyzer,
)

T = 0.010  # 10 ms


def nearest_rank(values, pct):
    """Percentile by nearest rank (the documented definition)."""
    v = sorted(values)
    return v[max(1, math.ceil(pct / 100 * len(v) - 1e-9)) - 1]


def bin_resolution_us(v):
    """Half-width of the histogram bin holding v (us), as documented in periods.py."""
    return 0.5 if v < HIST_LINEAR_US else v / HIST_SUB_BINS


def one(analyzer):
    (row,) = analyzer.result()
    return row


def test_exact_periods_give_exact_statistics():
    ts = 1_700_000_000.0 + np.arange(500) * T
    a = PeriodAnalyzer({0x123: T})
    a.add_chunk(np.full(500, 0x123), ts)
    r = one(a)
    assert (r["id"], r["extended"], r["direction"], r["count"]) == (0x123, False, "rx", 500)
    assert r["nominal_period_s"] == T and r["nominal_source"] == "dbc"
    p = r["period"]
    # Epoch timestamps near 1.7e9 s are float64 with 0.24 us steps.
    assert p["mean_s"] == pytest.approx(T, abs=1e-9)
    assert p["std_s"] < 3e-7
    assert p["min_s"] == pytest.approx(T, abs=3e-7) and p["max_s"] == pytest.approx(T, abs=3e-7)
    assert r["outside_10pct"] == 0
    assert r["gaps"] == {"count": 0, "max_s": None, "at_s": None}
    lat = r["lateness_us"]
    assert lat["count"] == 499
    assert lat["max"] < 0.5 and all(lat[k] == pytest.approx(0, abs=0.5) for k in ("p50", "p99_9"))
    assert r["first_s"] == 0.0 and r["last_s"] == pytest.approx(499 * T, abs=1e-6)


def test_exact_periods_relative_time_std_zero():
    ts = np.arange(200) * 0.0078125  # exactly representable
    a = PeriodAnalyzer({5: 0.0078125})
    a.add_chunk(np.full(200, 5), ts)
    p = one(a)["period"]
    assert p == {"mean_s": 0.0078125, "std_s": 0.0, "min_s": 0.0078125, "max_s": 0.0078125}


def test_gaps_count_max_and_time():
    k = np.arange(1000)
    keep = ~np.isin(k, [300, 301, 302, 700, 701, 850])  # gaps of 4T, 3T, 2T (not a gap)
    ts = k[keep] * T
    a = PeriodAnalyzer({0x10: T})
    a.add_chunk(np.full(ts.size, 0x10), ts)
    r = one(a)
    assert r["gaps"]["count"] == 2
    assert r["gaps"]["max_s"] == pytest.approx(4 * T, abs=1e-12)
    assert r["gaps"]["at_s"] == pytest.approx(299 * T, abs=1e-12)
    assert r["outside_10pct"] == 3  # 4T, 3T, 2T
    assert r["period"]["max_s"] == pytest.approx(4 * T, abs=1e-12)
    # Lost frames are misses, not lateness: every frame is on its own slot.
    assert r["lateness_us"]["count"] == ts.size - 1
    assert r["lateness_us"]["max"] == pytest.approx(0, abs=1e-6)
    missed = r["missed"]
    assert (missed["count"], missed["run_count"], missed["longest_run"]) == (6, 3, 3)
    assert [x["slots"] for x in missed["runs"]] == [3, 2, 1]
    assert [x["at_s"] for x in missed["runs"]] == pytest.approx([3.0, 7.0, 8.5], abs=1e-9)
    assert missed["fraction"] == pytest.approx(6 / 1000)


def jittered(n=1000):
    k = np.arange(n)
    off_us = (k % 10) * 7  # 0..63 us, on time every 10th frame
    off_us[105] = off_us[505] = 1500
    off_us[305] = 3000
    return k * T + off_us * 1e-6, off_us


def test_injected_jitter_exact_outside_count_and_percentiles():
    ts, off_us = jittered()
    a = PeriodAnalyzer({0x20: T})
    a.add_chunk(np.full(ts.size, 0x20), ts)
    r = one(a)
    periods = np.diff(off_us)  # us deviation of each period from T
    assert r["outside_10pct"] == int(np.count_nonzero(np.abs(periods) > 1000)) == 6
    assert r["gaps"]["count"] == 0
    lat = r["lateness_us"]
    expected = off_us[1:].tolist()  # frame 0 is the anchor
    assert lat["count"] == len(expected)
    assert lat["min"] == pytest.approx(0, abs=1e-6)
    assert lat["max"] == pytest.approx(3000, abs=1e-6)
    assert lat["avg"] == pytest.approx(np.mean(expected), abs=1e-6)
    for pct, key in ((50, "p50"), (90, "p90"), (99, "p99"), (99.9, "p99_9")):
        want = nearest_rank(expected, pct)
        assert abs(lat[key] - want) <= bin_resolution_us(want), key
    assert (lat["p50"], lat["p90"], lat["p99"]) == (35.0, 63.0, 63.0)  # 1 us bins: exact
    assert lat["p99_9"] == pytest.approx(3000, abs=1e-6)  # clamped to the exact max


def test_percentile_above_linear_range_is_bin_midpoint():
    k = np.arange(100)
    off_us = np.where(k % 10 == 5, 1500, 0)
    off_us[50] = 3000
    a = PeriodAnalyzer({0x20: T})
    a.add_chunk(np.full(100, 0x20), k * T + off_us * 1e-6)
    lat = one(a)["lateness_us"]
    # 99 samples: 89 zeros, 9 x 1500, 1 x 3000; nearest rank 90 is 1500 us, in the
    # 2 us bin {1500, 1501} (above 1024 us bins are 1/512 of an octave).
    assert lat["p90"] == 1500.5
    assert lat["p50"] == 0.0 and lat["p99"] == pytest.approx(3000, abs=1e-6)


def test_early_frame_reanchors_grid():
    ts = np.arange(50) * T
    ts[0] += 200e-6  # a late first frame: the next frames are early against its grid
    a = PeriodAnalyzer({1: T})
    a.add_chunk(np.ones(50, dtype=np.int64), ts)
    lat = one(a)["lateness_us"]
    assert lat["max"] == pytest.approx(0, abs=1e-6)


def test_slow_sender_clock_does_not_accumulate_lateness():
    n = 20000
    ts = np.arange(n) * T * (1 + 100e-6)  # sender 100 ppm slow against the logger
    a = PeriodAnalyzer({1: T})
    a.add_chunk(np.ones(n, dtype=np.int64), ts)
    assert one(a)["lateness_us"]["max"] < 2 * 16 * 100e-6 * T * 1e6  # bound in periods.py
    b = PeriodAnalyzer({1: T}, drift_window=0)
    b.add_chunk(np.ones(n, dtype=np.int64), ts)
    # Without it lateness grows 1 us a frame until a frame is (1 - SLOT_TOLERANCE) T late:
    # then it is taken for the next slot's frame (a miss that was not).
    rb = one(b)
    assert rb["lateness_us"]["max"] == pytest.approx(8999, abs=0.01)
    assert rb["missed"]["count"] == 2 and one(a)["missed"]["count"] == 0


def test_unknown_nominal_estimated_from_median_with_replay():
    k = np.arange(600)
    keep = ~np.isin(k, [20, 21, 400, 401, 402])  # a gap inside the estimation window
    ts = k[keep] * T
    a = PeriodAnalyzer()
    a.add_chunk(np.full(ts.size, 0x7FF), ts)
    r = one(a)
    assert r["nominal_source"] == "estimated"
    assert r["nominal_period_s"] == pytest.approx(T, abs=1e-12)
    assert r["gaps"]["count"] == 2
    assert r["gaps"]["at_s"] == pytest.approx(399 * T, abs=1e-12)
    assert r["gaps"]["max_s"] == pytest.approx(4 * T, abs=1e-12)
    assert r["outside_10pct"] == 2


def test_short_stream_estimates_at_result_without_mutation():
    ts = np.arange(10) * T
    a = PeriodAnalyzer()
    a.add_chunk(np.full(10, 3), ts)
    first = a.result()
    assert first == a.result()
    assert first[0]["nominal_period_s"] == pytest.approx(T)
    a.add_chunk(np.full(ESTIMATE_PERIODS, 3), (np.arange(ESTIMATE_PERIODS) + 10) * T)
    assert a.result()[0]["count"] == 10 + ESTIMATE_PERIODS


def test_single_frame_has_no_period_statistics():
    a = PeriodAnalyzer({0x100: T})
    a.add_chunk(np.array([0x100, 0x200]), np.array([1.0, 1.5]))
    r1, r2 = a.result()
    for r in (r1, r2):
        assert r["count"] == 1
        assert r["period"] is r["gaps"] is r["lateness_us"] is r["outside_10pct"] is None
    assert (r1["nominal_period_s"], r1["nominal_source"]) == (T, "dbc")
    assert (r2["nominal_period_s"], r2["nominal_source"]) == (None, None)
    assert r2["first_s"] == 0.5


def test_extended_and_direction_are_separate_streams():
    ids = np.array([0x100, 0x100, 0x100, 0x100, 0x100, 0x100])
    ext = np.array([False, True, False, True, False, False])
    tx = np.array([False, False, False, False, True, True])
    ts = np.arange(6) * 0.001
    a = PeriodAnalyzer({(0x100, True): 0.002, 0x100: 0.005})
    a.add_chunk(ids, ts, extended=ext, tx=tx)
    rows = a.result()
    assert [(r["extended"], r["direction"], r["count"]) for r in rows] == [
        (False, "rx", 2), (False, "tx", 2), (True, "rx", 2),
    ]  # fmt: skip
    assert [r["nominal_period_s"] for r in rows] == [0.005, 0.005, 0.002]
    # Default: ids above 0x7FF are extended.
    b = PeriodAnalyzer()
    b.add_chunk(np.array([0x18FF0001, 0x123]), np.array([0.0, 0.1]))
    assert [(r["id"], r["extended"]) for r in b.result()] == [(0x123, False), (0x18FF0001, True)]


def test_out_of_order_frame_is_counted_and_skipped():
    ts = np.array([0.0, 0.01, 0.02, 0.015, 0.03])
    a = PeriodAnalyzer({1: T})
    a.add_chunk(np.ones(5, dtype=np.int64), ts)
    r = one(a)
    assert r["out_of_order"] == 1 and r["count"] == 4
    assert r["period"]["max_s"] == pytest.approx(0.01)


def test_shape_mismatch_message():
    with pytest.raises(ValueError) as exc:
        PeriodAnalyzer().add_chunk(np.zeros(3), np.zeros(2))
    assert str(exc.value) == (
        "add_chunk: expected 1-d ids and timestamps of one length, but got shapes (3,) and (2,)"
    )


@settings(max_examples=25, deadline=None)
@given(st.lists(st.integers(1, 400), min_size=1, max_size=8), st.booleans())
def test_chunking_does_not_change_results(cuts, known):
    rng = np.random.default_rng(7)
    n = 1200
    ids = rng.choice(np.array([0x10, 0x20, 0x18DA00F1]), n)
    ts = np.cumsum(rng.uniform(0.001, 0.004, n))
    nominal = {0x10: 0.006, 0x20: 0.009} if known else {}
    whole = PeriodAnalyzer(nominal)
    whole.add_chunk(ids, ts)
    parts = PeriodAnalyzer(nominal)
    edges = np.unique(np.clip(np.cumsum(cuts), 0, n))
    for lo, hi in zip(np.r_[0, edges], np.r_[edges, n]):
        parts.add_chunk(ids[lo:hi], ts[lo:hi])
    assert parts.result() == whole.result()


def test_histogram_bins_in_the_result():
    from bevhil.reports.periods import bin_width_us

    k = np.arange(100)
    off_us = np.where(k % 10 == 5, 1500, 0)
    off_us[50] = 3001
    a = PeriodAnalyzer({0x20: T})
    a.add_chunk(np.full(100, 0x20), k * T + off_us * 1e-6)
    h = one(a)["lateness_us"]["histogram"]
    assert h == {"us": [0, 1500, 3000], "count": [88, 10, 1]}
    assert [bin_width_us(u) for u in (0, 1023, 1024, 1500, 2047, 2048, 3000)] == [1, 1, 2, 2, 2, 4, 4]
