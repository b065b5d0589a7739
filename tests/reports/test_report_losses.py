"""Issue 15: ``bevhil report`` reads runs through bevhil.rundir, reads the CAN log once,
and shows a loss prominently (LOSS lines first, a red box at the top of report.html,
``recording`` in report.json)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from bevhil.reports.runreport import validate, write_report
from bevhil.rt.recorder import Recorder
from bevhil.rt.timing import TC

DBC = Path(__file__).resolve().parents[2] / "dbc" / "bevhil.dbc"


def _feed(rec: Recorder, cycles: int) -> None:
    t0 = time.time()
    for k in range(cycles):
        tb = rec.timing
        row = tb.cur[tb.n]
        row[:] = 0.0
        row[TC["cycle"]] = k
        row[TC["due_s"]] = k * 1e-3
        row[TC["late_s"]] = 5e-6
        row[TC["state"]] = 2
        tb.commit()
        if k % 10 == 0:
            rec.frame(can.Message(timestamp=t0 + k * 1e-3, arbitration_id=0x200,
                                  data=bytes(8), is_rx=False, is_extended_id=False,
                                  channel="vcan0"))
            tr = rec.trace
            tr.cur[tr.n, :] = k * 1e-3
            tr.commit()
        rec.tick(k * 1e-3)


def _run(tmp_path: Path, name: str, **kw) -> Path:
    run = tmp_path / name
    rec = Recorder(run, can_log="can.blf", period_s=1e-3, **kw)
    rec.start({"dbc": str(DBC)})
    rec.arm_flush(0.0)
    _feed(rec, 1000)
    rec.stop()
    return run


def _report(run: Path) -> subprocess.CompletedProcess:
    r = subprocess.run([sys.executable, "-m", "bevhil", "report", str(run)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return r


def test_a_complete_run_says_nothing_was_lost(tmp_path):
    run = _run(tmp_path, "ok")
    r = _report(run)
    assert "LOSS" not in r.stdout
    rep = json.loads((run / "report.json").read_text())
    validate(rep)
    assert rep["recording"]["state"] == "stopped" and rep["recording"]["loss"] is False
    assert rep["recording"]["frames_read"] == 100
    html = (run / "report.html").read_text()
    assert "Recording: stopped, nothing lost." in html and "recording-loss" not in html


def test_dropped_frames_are_shown_first_and_at_the_top(tmp_path):
    """Frames the loop had to drop (5 may wait for the writer, a push every second): LOSS
    lines before anything else, with file, count and why; a red box in report.html."""
    run = _run(tmp_path, "drop", queue_size=5, push_interval_s=10.0, flush_interval_s=10.0)
    r = _report(run)
    lines = r.stdout.splitlines()
    assert lines[0] == "LOSS: the recording is incomplete (state stopped); see report.html"
    assert lines[1].startswith("LOSS: can.blf: 95 frames: 95 dropped in the loop's "
                               "process (buffer full: the writer was behind or gone)")
    rep = json.loads((run / "report.json").read_text())
    assert rep["recording"]["loss"] is True
    assert [(e["file"], e["count"]) for e in rep["recording"]["losses"]] == [("can.blf", 95)]
    html = (run / "report.html").read_text()
    top = html.index('<div class="loss" id="recording-loss"><h2>Recording incomplete</h2>')
    assert top < html.index("<h2>Loop timing</h2>")
    assert "<td>can.blf</td><td>frames</td><td>95</td>" in html


_CUT = r"""
import os, signal, sys, time
import can
from bevhil.rt.recorder import Recorder
from bevhil.rt.timing import TC
rec = Recorder(sys.argv[1], can_log="can.blf", period_s=1e-3, flush_interval_s=0.05)
rec.start({"dbc": sys.argv[2]})
rec.arm_flush(0.0)
for k in range(500):
    tb = rec.timing
    tb.cur[tb.n, :] = 0.0
    tb.cur[tb.n, TC["cycle"]] = k
    tb.cur[tb.n, TC["due_s"]] = k * 1e-3
    tb.commit()
    if k % 10 == 0:
        rec.frame(can.Message(timestamp=1.7e9 + k * 1e-3, arbitration_id=0x200, data=bytes(8)))
    rec.tick(k * 1e-3)
rec.tick(1.0)
time.sleep(1.0)
os.killpg(0, signal.SIGKILL)  # the loop's process and its writer at once: a power cut
"""


def test_a_run_cut_short_says_so(tmp_path):
    run = tmp_path / "cut"
    p = subprocess.run([sys.executable, "-c", _CUT, str(run), str(DBC)], capture_output=True,
                       text=True, timeout=120, start_new_session=True)
    assert p.returncode == -9, p.stderr
    r = _report(run)
    assert r.stdout.splitlines()[1].startswith(
        "LOSS: run: records: unknown: the run ended without the final part of meta.json")
    rep = json.loads((run / "report.json").read_text())
    assert rep["recording"]["state"] == "running" and rep["recording"]["loss"] is True


def test_the_can_log_is_read_once(tmp_path, monkeypatch):
    run = _run(tmp_path, "once")
    opened = []
    real = can.LogReader

    def counting(path, *a, **kw):
        opened.append(Path(path).name)
        return real(path, *a, **kw)

    monkeypatch.setattr(can, "LogReader", counting)
    out = write_report(run, str(DBC))
    assert opened == ["can.blf"]
    rep = json.loads(out["json"].read_text())
    assert {m["name"]: m["count"] for m in rep["messages"]} == {"MotorStatus": 100}


def test_an_older_run_is_reported_as_unchecked_not_lost(tmp_path):
    run = _run(tmp_path, "old")
    meta = json.loads((run / "meta.json").read_text())
    meta["recording"] = {"can_log": "can.blf", "frames_logged": 100, "dropped_frames": 0}
    (run / "meta.json").write_text(json.dumps(meta))
    r = _report(run)
    assert "LOSS" not in r.stdout
    rep = json.loads((run / "report.json").read_text())
    assert rep["recording"]["state"] == "unknown" and rep["recording"]["loss"] is False
    assert rep["recording"]["losses"][0]["kind"] == "unchecked"


@pytest.mark.parametrize("name", ["report.json", "report.html", "report.png"])
def test_report_files_are_written_atomically(tmp_path, name):
    run = _run(tmp_path, "atomic")
    write_report(run, str(DBC))
    assert (run / name).stat().st_size > 0
    assert not [p for p in run.iterdir() if ".tmp-" in p.name]


def test_report_json_to_stdout_still_says_the_loss_on_stderr(tmp_path, capsys):
    """Issue 22: with ``--json -`` stdout is the JSON's alone; the LOSS lines go to stderr."""
    from bevhil.cli import main

    run = _run(tmp_path, "drop", queue_size=5, push_interval_s=10.0, flush_interval_s=10.0)
    assert main(["report", str(run), "--json", "-"]) == 0
    cap = capsys.readouterr()
    doc = json.loads(cap.out)  # nothing but the JSON on stdout: report.json's document
    assert doc == json.loads((run / "report.json").read_text())
    assert doc["schema"] == "bevhil.report/2" and doc["recording"]["loss"] is True
    lines = cap.err.splitlines()
    assert lines[0] == "LOSS: the recording is incomplete (state stopped); see report.html"
    assert lines[1].startswith("LOSS: can.blf: 95 frames: 95 dropped")
