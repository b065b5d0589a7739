"""Lost frames are misses, not lateness (issue 22, part 1): synthetic candump captures.

Every capture is a candump ``-L`` text file with whole-microsecond timestamps, written
here frame by frame, so the expected slots, misses and lateness are known exactly. A
sender with nominal period T releases frame k at ``k T`` (its own clock) and the frame
appears ``offset_k >= 0`` later; lateness against the own slot is then ``offset_k`` less
the smallest offset the grid is anchored on.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from bevhil import cli
from bevhil.reports.capture import RESULT_SCHEMA, analyze_capture, format_table
from bevhil.reports.periods import DRIFT_WINDOW, SLOT_TOLERANCE, PeriodAnalyzer

T = 0.010
T0_US = 1_700_000_000 * 1_000_000
DBC_TEXT = """VERSION ""

NS_ :

BS_:

BU_: PLANT

BO_ 528 BatteryStatus: 8 PLANT
 SG_ PackVoltage : 0|16@1+ (0.1,0) [0|6553.5] "V" Vector__XXX

BO_ 784 PlantStatus: 8 PLANT
 SG_ PlantState : 0|8@1+ (1,0) [0|255] "" Vector__XXX

BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;
BA_DEF_DEF_ "GenMsgCycleTime" 0;
BA_ "GenMsgCycleTime" BO_ 528 10;
BA_ "GenMsgCycleTime" BO_ 784 100;
"""


def capture(path: Path, streams: list[tuple[int, np.ndarray]]) -> Path:
    """Write (id, times in us since the start) streams, merged by time, as candump -L."""
    rows = sorted((int(t), arb) for arb, ts in streams for t in np.rint(ts))
    with open(path, "w") as fh:
        for t, arb in rows:
            us = T0_US + t
            fh.write(f"({us // 1_000_000}.{us % 1_000_000:06d}) can0 {arb:03X}#0011223344556677\n")
    return path


def sender(n: int, period_us: float = 10_000.0, jitter_us: float = 200.0, seed: int = 1,
           rate_error: float = 0.0, lost=()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(times in us of the frames that arrive, offsets of all frames, kept mask)."""
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    offsets = rng.uniform(0.0, jitter_us, n)
    release = k * period_us * (1.0 + rate_error)
    keep = np.ones(n, dtype=bool)
    keep[list(lost)] = False
    return (release + offsets)[keep], offsets, keep


def only(result: dict) -> dict:
    (m,) = result["messages"]
    return m


@pytest.fixture
def dbc(tmp_path) -> Path:
    p = tmp_path / "plant.dbc"
    p.write_text(DBC_TEXT)
    return p


def test_issue_capture_61_of_3000_lost_reads_as_misses_not_lateness(tmp_path, dbc):
    """The issue's reproduction: 10 ms, sender jitter <= 200 us, 61 of 3000 frames lost,
    read lateness p99 10,344 us and max 10,412 us and had no missed count."""
    rng = np.random.default_rng(22)
    lost = rng.choice(np.arange(1, 2999), 61, replace=False)
    ts, off, keep = sender(3000, lost=lost)
    path = capture(tmp_path / "c.log", [(0x210, ts)])
    r = analyze_capture(path, dbc_path=dbc)
    m = only(r)
    assert (m["name"], m["count"], m["nominal_source"]) == ("BatteryStatus", 2939, "dbc")
    missed = m["missed"]
    assert missed["count"] == 61
    assert missed["fraction"] == pytest.approx(61 / 3000)
    assert sum(run["slots"] for run in missed["runs"]) == 61
    assert missed["run_count"] == len(missed["runs"])
    # each run starts at the grid time of its first lost slot (within the jitter)
    firsts = sorted(int(k) for k in lost if k - 1 not in set(lost))
    assert [round(run["at_s"] / T) for run in missed["runs"]] == firsts
    for run, k in zip(missed["runs"], firsts, strict=True):
        assert abs(run["at_s"] - k * T) <= 200e-6
    lat = m["lateness_us"]
    assert lat["count"] == 2938  # every frame but the first, the one after a loss included
    assert lat["max"] <= 200.0 and lat["p99"] <= 200.0 and lat["p99_9"] <= 200.0
    # at most the offset above the least-delayed frame (the drift tracking may move the
    # grid onto the least-delayed frames of recent windows, never earlier)
    want = off[keep][1:] - off[keep].min()
    assert lat["max"] <= want.max() + 1.0 and lat["avg"] <= want.mean() + 1.0
    assert lat["avg"] >= want.mean() - 50.0
    assert sum(lat["histogram"]["count"]) == 2938


def test_one_lost_frame(tmp_path, dbc):
    ts, off, keep = sender(1000, lost=[500])
    m = only(analyze_capture(capture(tmp_path / "c.log", [(0x210, ts)]), dbc_path=dbc))
    assert m["missed"]["count"] == 1 and m["missed"]["longest_run"] == 1
    (run,) = m["missed"]["runs"]
    assert run["slots"] == 1 and abs(run["at_s"] - 5.0) <= 200e-6
    assert m["lateness_us"]["count"] == 998
    assert m["lateness_us"]["max"] <= 200.0
    # the period across the loss is still counted where periods are
    assert m["gaps"]["count"] == 0 or m["gaps"]["max_s"] == pytest.approx(0.02, abs=2e-4)
    assert m["period"]["max_s"] == pytest.approx(0.02, abs=2e-4)


def test_burst_of_losses(tmp_path, dbc):
    lost = [*range(1000, 1005), *range(2000, 2003), 2500]
    ts, off, keep = sender(3000, lost=lost)
    m = only(analyze_capture(capture(tmp_path / "c.log", [(0x210, ts)]), dbc_path=dbc))
    missed = m["missed"]
    assert (missed["count"], missed["run_count"], missed["longest_run"]) == (9, 3, 5)
    assert [run["slots"] for run in missed["runs"]] == [5, 3, 1]
    assert [round(run["at_s"] / T) for run in missed["runs"]] == [1000, 2000, 2500]
    assert missed["resyncs"] == 0
    assert m["lateness_us"]["max"] <= 200.0
    assert m["gaps"]["count"] >= 2 and m["gaps"]["max_s"] == pytest.approx(0.06, abs=2e-4)


def test_late_frame_within_the_period_is_late_not_missed(tmp_path, dbc):
    ts, off, keep = sender(1000, jitter_us=50.0)
    k = np.arange(1000)
    late = {300: 4000.0, 600: 8500.0}  # 0.4 T and 0.85 T late
    for i, d in late.items():
        ts[i] += d
    # and a lost frame followed by a late one: a miss and then lateness
    keep = k != 800
    ts[801] += 3000.0
    m = only(analyze_capture(capture(tmp_path / "c.log", [(0x210, ts[keep])]), dbc_path=dbc))
    assert m["missed"]["count"] == 1
    assert [round(r["at_s"] / T) for r in m["missed"]["runs"]] == [800]
    lat = m["lateness_us"]
    assert lat["count"] == 998
    # the late frames' delays, within the 50 us jitter the grid sits on
    assert lat["max"] == pytest.approx(8500, abs=51.0)
    values = np.repeat(lat["histogram"]["us"], lat["histogram"]["count"])
    assert list(values[-3:]) == pytest.approx([3000, 4000, 8500], abs=51.0)
    assert (values < 100).sum() == 995  # every other frame: its jitter only
    # a frame (1 - SLOT_TOLERANCE) T or more late is taken for the next slot's frame
    ts2 = sender(100, jitter_us=0.0)[0]
    ts2[50] += (1.0 - SLOT_TOLERANCE / 2) * 10_000.0
    m2 = only(analyze_capture(capture(tmp_path / "d.log", [(0x210, ts2)]), dbc_path=dbc))
    assert m2["missed"]["count"] == 1 and m2["lateness_us"]["max"] == pytest.approx(0, abs=1)


@pytest.mark.parametrize("ppm", [-100.0, 100.0, 500.0])
def test_clock_drifting_sender(tmp_path, dbc, ppm):
    """A sender clock off by ``ppm`` against the logger's, with losses: every miss is
    counted, and lateness stays within the jitter plus the documented drift allowance."""
    n = 20_000
    lost = list(range(97, n - 1, 97)) + [5000, 5001, 5002]
    ts, off, keep = sender(n, rate_error=ppm * 1e-6, lost=lost)
    m = only(analyze_capture(capture(tmp_path / "c.log", [(0x210, ts)]), dbc_path=dbc))
    assert m["missed"]["count"] == len(set(lost))
    assert m["missed"]["resyncs"] == 0
    bound_us = 200.0 + 2 * DRIFT_WINDOW * abs(ppm) * 1e-6 * T * 1e6
    assert m["lateness_us"]["max"] <= bound_us
    assert m["lateness_us"]["count"] == m["count"] - 1


def test_long_silence_resynchronises(tmp_path, dbc):
    """A sender silent for 50 periods that restarts 3.3 ms out of phase: the missed slots
    are the rounded silence, the grid follows the new phase at once."""
    a, off_a, _ = sender(500, seed=3)
    b, off_b, _ = sender(500, seed=4)
    b = b + 550 * 10_000.0 + 3300.0
    m = only(analyze_capture(capture(tmp_path / "c.log", [(0x210, np.r_[a, b])]), dbc_path=dbc))
    missed = m["missed"]
    assert (missed["count"], missed["resyncs"]) == (50, 1)
    assert [round(r["at_s"] / T) for r in missed["runs"]] == [500]
    assert m["lateness_us"]["count"] == 998  # the frame ending the silence has no sample
    assert m["lateness_us"]["max"] <= 200.0


def test_slow_messages_and_estimated_periods(tmp_path, dbc):
    """A 100 ms message (the demo's PlantStatus read p99 100,031 us) and a message the DBC
    does not know, each with lost frames."""
    slow, _, _ = sender(300, period_us=100_000.0, lost=[100, 200, 201])
    other, _, _ = sender(2000, period_us=20_000.0, seed=9, lost=[150, 1500])
    r = analyze_capture(capture(tmp_path / "c.log", [(0x310, slow), (0x555, other)]),
                        dbc_path=dbc)
    ps, un = r["messages"]
    assert (ps["name"], ps["missed"]["count"], ps["missed"]["run_count"]) == ("PlantStatus", 3, 2)
    assert ps["lateness_us"]["max"] <= 200.0
    assert (un["name"], un["nominal_source"]) == (None, "estimated")
    assert un["nominal_period_s"] == pytest.approx(0.020, abs=2e-5)
    assert un["missed"]["count"] == 2 and un["lateness_us"]["max"] <= 250.0


def test_missed_frames_in_json_and_table_of_the_cli(tmp_path, dbc, capsys):
    ts, _, _ = sender(1000, lost=[100, 101, 700])
    path = capture(tmp_path / "c.log", [(0x210, ts)])
    out = tmp_path / "r.json"
    assert cli.main(["jitter", str(path), "--dbc", str(dbc), "--json", str(out)]) == 0
    text = capsys.readouterr().out.splitlines()
    head = text[2].split()
    row = dict(zip(head[:5], text[4].split()[:5], strict=True))
    assert row == {"id": "0x210", "name": "BatteryStatus", "dir": "rx", "count": "997",
                   "missed": "3"}
    assert text[-2] == "missed frames (time of the first slot of each run, since the first frame):"
    assert text[-1].startswith("  0x210 BatteryStatus rx: 3 missed (0.3 % of 1000 slots of "
                               "10 ms) in 2 runs, longest 2; at 1.000 s (2 in a row), 7.000 s")
    data = json.loads(out.read_text())
    assert data["schema"] == RESULT_SCHEMA["properties"]["schema"]["const"] == "bevhil.jitter/2"
    (m,) = data["messages"]
    assert m["missed"]["count"] == 3
    assert [(round(x["at_s"], 2), x["slots"]) for x in m["missed"]["runs"]] == [(1.0, 2), (7.0, 1)]


def test_runs_listed_are_bounded_counts_complete():
    n = 5000
    ts = np.arange(n) * T
    keep = np.arange(n) % 2 == 0  # every other frame lost: 2499 runs
    a = PeriodAnalyzer({1: T}, missed_runs=10)
    a.add_chunk(np.ones(int(keep.sum()), dtype=np.int64), ts[keep])
    (r,) = a.result()
    assert (r["missed"]["count"], r["missed"]["run_count"]) == (2499, 2499)
    assert len(r["missed"]["runs"]) == 10
    assert r["missed"]["fraction"] == pytest.approx(2499 / 4999)
    assert r["lateness_us"]["max"] == pytest.approx(0, abs=1e-6)


def test_chunked_feeding_keeps_slots():
    ts, _, _ = sender(3000, lost=[10, 11, 12, 1500])
    ts = ts * 1e-6
    whole = PeriodAnalyzer({1: T})
    whole.add_chunk(np.ones(ts.size, dtype=np.int64), ts)
    parts = PeriodAnalyzer({1: T})
    for lo in range(0, ts.size, 7):
        parts.add_chunk(np.ones(ts[lo:lo + 7].size, dtype=np.int64), ts[lo:lo + 7])
    assert whole.result() == parts.result()
    assert whole.result()[0]["missed"]["count"] == 4
    assert math.isfinite(whole.result()[0]["lateness_us"]["avg"])


def test_format_table_without_misses_has_no_missed_section(tmp_path, dbc):
    ts, _, _ = sender(200)
    r = analyze_capture(capture(tmp_path / "c.log", [(0x210, ts)]), dbc_path=dbc)
    text = format_table(r)
    assert "missed frames" not in text
    assert text.splitlines()[4].split()[4] == "0"
