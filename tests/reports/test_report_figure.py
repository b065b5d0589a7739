"""Issue 22, part 4: report.png says what it shows (run, config, date in the title), draws
overruns and deadline misses as ticks along the top instead of at lateness 0, and keeps
every histogram's bars (the 100 ms messages' few frames included) clear of the axes' frame
and wide enough to see. The figure is captured as drawn (matplotlib's own objects) from a
report of a synthetic run folder: timing.bin and a candump log written here, one overrun,
a lost frame, a 100 ms message. (Looked at as a PNG on a real demo run when changed.)"""

from __future__ import annotations

import json
from pathlib import Path

import can
import numpy as np
import pytest

from bevhil.reports.runreport import write_report
from bevhil.rt.timing import TIMING_COLUMNS, timing_header


def _run(tmp_path, config_source):
    n = 2000
    col = {c: i for i, c in enumerate(TIMING_COLUMNS)}
    rows = np.zeros((n, len(TIMING_COLUMNS)))
    rows[:, col["cycle"]] = np.arange(n)
    rows[:, col["due_s"]] = np.arange(n) * 1e-3
    rows[:, col["late_s"]] = 20e-6
    rows[:, col["compute_s"]] = 40e-6
    rows[700, col["overrun"]] = 1
    rows[700, col["late_s"]] = 0.0  # an overrun whose own wake was on time
    with open(tmp_path / "timing.bin", "wb") as fh:
        fh.write(timing_header(1e-3))
        fh.write(rows.astype("<f8").tobytes())
    with can.Logger(str(tmp_path / "can.log")) as log:
        for k in range(200):  # 0x123 every 10 ms, frame 50 lost; 0x456 every 100 ms
            if k != 50:
                log(can.Message(timestamp=100.0 + k * 0.010 + 30e-6 * (k % 3),
                                arbitration_id=0x123, data=b"\0", is_extended_id=False))
            if k % 10 == 0:
                log(can.Message(timestamp=100.0 + k * 0.010 + 1e-3 * (k % 7 == 0),
                                arbitration_id=0x456, data=b"\0", is_extended_id=False))
    (tmp_path / "meta.json").write_text(json.dumps({
        "config_source": config_source, "bevhil": {"started_utc": "2026-12-15T10:00:00Z"},
        "recording": {"can_log": "can.log"}}))
    return tmp_path


@pytest.fixture(scope="module")
def drawn(tmp_path_factory):
    """(the figure as drawn, report.json) of one synthetic run with the default config."""
    return _drawn(tmp_path_factory.mktemp("run"), "<defaults>")


def _drawn(tmp_path, config_source):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seen = {}
    real = plt.Figure.savefig

    def spy(fig, *a, **k):
        seen["fig"] = fig
        return real(fig, *a, **k)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(plt.Figure, "savefig", spy)
        out = write_report(_run(tmp_path, config_source))
    assert out["png"].read_bytes()[:4] == b"\x89PNG"
    return seen["fig"], json.loads(out["json"].read_text())


def test_title_names_run_config_and_date(drawn):
    from bevhil.reports.runfigures import _title

    fig, rep = drawn
    assert fig._suptitle.get_text() == (
        f"bevhil run {Path(rep['run_dir']).name} · config built-in defaults (the paper's car) "
        f"· started 2026-12-15 10:00:00Z · 2000 cycles of 1 ms (2.0 s)")
    rep = {**rep, "run": {**rep["run"], "config_source": "/etc/bevhil/bench.toml"}}
    assert " · config bench.toml · " in _title(rep)


def test_overruns_are_ticks_along_the_top_not_at_lateness_0(drawn):
    fig, rep = drawn
    (ax,) = [a for a in fig.axes if a.get_title(loc="left") == "Loop: wake lateness per cycle"]
    (over,) = [ln for ln in ax.get_lines() if ln.get_label().startswith("overrun")]
    assert over.get_label() == "overrun (1)" and rep["loop"]["overruns"]["count"] == 1
    assert over.get_transform() != ax.transData  # y in axes fractions, x in seconds
    assert list(over.get_ydata()) == [0.96] and over.get_xdata()[0] == pytest.approx(0.7)
    assert ax.get_ylim()[0] < 0.0  # on-time cycles stand clear of the bottom frame


def test_histogram_bars_stand_clear_of_the_frame_and_are_not_hairlines(drawn):
    fig, rep = drawn
    panels = [a for a in fig.axes if a.get_xlabel() == "lateness against own slot (µs)"]
    slow = {m["id_hex"]: m for m in rep["messages"]}["0x456"]
    assert slow["nominal_period_s"] == pytest.approx(0.1)
    assert len(panels) == 2 and any("100 ms" in a.get_title() for a in panels)
    (fast,) = [a.get_title() for a in panels if a.get_title().startswith("0x123 ")]
    assert fast.endswith("199 frames, 1 missed")
    for ax in panels + [a for a in fig.axes if a.get_title() == "Loop: lateness and compute time"]:
        lo, hi = ax.get_xlim()
        bars = [p for p in ax.patches if p.get_height() > 0]
        assert bars, ax.get_title()
        assert lo < min(b.get_x() for b in bars)  # the 0 µs bar is not the frame's edge
        assert hi > max(b.get_x() + b.get_width() for b in bars)
        width_px = ax.transData.transform((bars[0].get_width(), 0))[0] - ax.transData.transform(
            (0, 0))[0]
        assert width_px >= 2.0, (ax.get_title(), width_px)  # at 100 dpi: a bar, not a hairline
