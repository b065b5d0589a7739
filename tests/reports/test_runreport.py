"""bevhil report: exact statistics on a synthetic run, schema, and a real recorded run."""

import json
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from crccheck.crc import Crc8SaeJ1850

from bevhil.reports.runreport import REPORT_SCHEMA, ReportError, build_report, validate, write_report
from bevhil.rt.timing import TIMING_COLUMNS, timing_header

ROOT = Path(__file__).resolve().parents[2]
DBC = ROOT / "dbc/bevhil.dbc"


def _write_timing(path, rows, period=1e-3):
    with open(path, "wb") as fh:
        fh.write(timing_header(period))
        fh.write(np.asarray(rows, dtype="<f8").tobytes())


def _synthetic_run(tmp_path, n=1000):
    """1000 cycles at 1 ms: lateness k us for cycle k % 100 (0..99 us), compute 50 us,
    an overrun at cycle 500 followed by 2 skipped deadlines."""
    rows = np.zeros((n, len(TIMING_COLUMNS)))
    col = {c: i for i, c in enumerate(TIMING_COLUMNS)}
    k = np.arange(n)
    k[501:] += 2  # two deadlines skipped after cycle 500
    rows[:, col["cycle"]] = k
    rows[:, col["due_s"]] = k * 1e-3
    rows[:, col["late_s"]] = (np.arange(n) % 100) * 1e-6 + 1e-8
    rows[:, col["compute_s"]] = 50e-6
    rows[:, col["rx"]] = 1
    rows[:, col["tx"]] = 2
    rows[500, col["overrun"]] = 1
    rows[500, col["skipped"]] = 2
    rows[:, col["state"]] = 2
    _write_timing(tmp_path / "timing.bin", rows)
    # CAN log: MotorCommand every 10 ms (counter i % 16) echoed in MotorStatus 3 ms later
    db = cantools.database.load_file(str(DBC), strict=True)
    cmd = db.get_message_by_name("MotorCommand")
    st = db.get_message_by_name("MotorStatus")
    with can.Logger(str(tmp_path / "can.log")) as log:
        for i in range(100):
            t = 100.0 + i * 0.010
            vals = {"TorqueRequest": 10.0, "SpeedRequest": 0.0, "ControlMode": 1,
                    "Enable": 1, "AliveCounter": i % 16, "Checksum": 0}
            data = bytearray(cmd.encode(vals))
            data[7] = Crc8SaeJ1850.calc(data[:7])
            log(can.Message(timestamp=t, arbitration_id=cmd.frame_id, data=data,
                            is_extended_id=False, is_rx=True))
            svals = {"MotorSpeed": 0.0, "MotorTorque": 0.0, "MotorCurrent": 0.0,
                     "MotorVoltage": 0.0, "CommandCounterEcho": i % 16}
            sdata = st.encode(svals)
            log(can.Message(timestamp=t + 0.003, arbitration_id=st.frame_id, data=sdata,
                            is_extended_id=False, is_rx=False))
    (tmp_path / "meta.json").write_text(json.dumps(
        {"dbc": str(DBC), "recording": {"can_log": "can.log"}}))
    return tmp_path


def test_synthetic_run_gives_exact_statistics(tmp_path):
    rep = build_report(_synthetic_run(tmp_path))
    validate(rep)
    loop = rep["loop"]
    assert loop["cycles"] == 1000 and loop["period_s"] == 1e-3
    lat = loop["lateness_us"]
    # 10 copies of each of 0..99 us: nearest-rank percentiles
    assert (lat["min"], lat["p50"], lat["p90"], lat["p99"], lat["p99_9"], lat["max"]) == \
        (0.0, 49.0, 89.0, 98.0, 99.0, 99.0)
    assert lat["avg"] == pytest.approx(49.5)
    assert loop["compute_us"]["p99"] == 50.0
    assert loop["overruns"] == {"count": 1, "times_s": [0.5]}
    assert loop["deadline_misses"]["count"] == 2
    assert loop["deadline_misses"]["fraction"] == pytest.approx(2 / 1002)
    assert loop["frames_in"] == 1000 and loop["frames_out"] == 2000
    cl = rep["command_latency"]
    assert cl["commands"] == 100 and cl["echoed"] == 100
    assert cl["latency_ms"]["p50"] == pytest.approx(3.0) and cl["latency_ms"]["max"] == pytest.approx(3.0)
    assert cl["bound_s"] == pytest.approx(0.012) and cl["within_bound"] is True
    names = {m["name"]: m for m in rep["messages"]}
    assert names["MotorCommand"]["count"] == 100
    assert names["MotorCommand"]["period"]["mean_s"] == pytest.approx(0.010, abs=1e-9)
    assert names["MotorCommand"]["outside_10pct"] == 0


def test_schema_rejects_a_broken_report(tmp_path):
    rep = build_report(_synthetic_run(tmp_path))
    del rep["loop"]["lateness_us"]["p99"]
    with pytest.raises(ReportError, match=r"report.loop.lateness_us.p99: expected a value, "
                                          r"but it is missing"):
        validate(rep)
    rep = build_report(tmp_path)
    rep["schema"] = "other"
    with pytest.raises(ReportError, match="report.schema: expected 'bevhil.report/2'"):
        validate(rep)
    assert REPORT_SCHEMA["properties"]["schema"]["const"] == "bevhil.report/2"


def test_missing_run_dir_and_timing(tmp_path):
    with pytest.raises(ReportError, match="expected a run directory, but it does not exist"):
        build_report(tmp_path / "nope")
    with pytest.raises(ReportError, match="expected timing.bin in the run directory"):
        build_report(tmp_path)


class _Checker(HTMLParser):
    VOID = {"meta", "img", "br", "hr", "link", "input"}

    def __init__(self):
        super().__init__()
        self.stack, self.errors, self.srcs = [], [], []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        for k in ("src", "href"):
            if k in a:
                self.srcs.append(a[k])
        if tag not in self.VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"unbalanced </{tag}>")
        else:
            self.stack.pop()


def test_real_recorded_run_produces_png_and_self_contained_html(tmp_path):
    run_dir = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "bevhil", "run", "--config",
                        str(ROOT / "configs/paper-2010.toml"), "--interface", "virtual",
                        "--channel", "report-test", "--duration", "1.5", "--record",
                        str(run_dir)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([sys.executable, "-m", "bevhil", "report", str(run_dir)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    rep = json.loads((run_dir / "report.json").read_text())
    validate(rep)
    assert rep["loop"]["cycles"] > 0
    assert {m["name"] for m in rep["messages"]} >= {"MotorStatus", "BatteryStatus",
                                                    "VehicleStatus", "PlantStatus"}
    assert (run_dir / "report.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    html = (run_dir / "report.html").read_text()
    assert html.startswith("<!DOCTYPE html>")
    chk = _Checker()
    chk.feed(html)
    assert not chk.errors and chk.stack == []
    assert chk.srcs and all(s.startswith("data:image/png;base64,") for s in chk.srcs)
    assert "http://" not in html and "https://" not in html


def test_lost_frames_are_missed_in_json_html_and_figure(tmp_path):
    """Issue 22: MotorCommand frames 30 and 60..62 lost (the echo after each still comes):
    report.json counts 4 missed slots at their times, lateness stays 0; report.html lists
    them; report.png is drawn (looked at as a PNG when the figure changed)."""
    run = _synthetic_run(tmp_path)
    path = run / "can.log"
    with can.LogReader(str(path)) as reader:
        msgs = list(reader)
    lost = {round(100.0 + i * 0.010, 6) for i in (30, 60, 61, 62)}
    keep = [m for m in msgs if not (m.arbitration_id == 0x100 and round(m.timestamp, 6) in lost)]
    assert len(keep) == len(msgs) - 4
    path.unlink()
    with can.Logger(str(path)) as log:
        for m in keep:
            log(m)
    out = write_report(run)
    rep = json.loads(out["json"].read_text())
    validate(rep)
    assert rep["schema"] == "bevhil.report/2"
    cmd = {m["name"]: m for m in rep["messages"]}["MotorCommand"]
    assert cmd["count"] == 96
    assert cmd["missed"]["count"] == 4 and cmd["missed"]["longest_run"] == 3
    assert [(round(r["at_s"], 6), r["slots"]) for r in cmd["missed"]["runs"]] == [(0.3, 1), (0.6, 3)]
    assert cmd["lateness_us"]["max"] == pytest.approx(0, abs=1.0)  # not a period late
    st = {m["name"]: m for m in rep["messages"]}["MotorStatus"]
    assert st["missed"]["count"] == 0
    html = out["html"].read_text()
    assert "<h2>Missed frames</h2>" in html
    assert ("<tr><td>MotorCommand</td><td>0x100</td><td>rx</td><td>4</td><td>100</td>"
            "<td>4 %</td><td>2</td><td>3</td>") in html
    assert "0.300, 0.600 ×3" in html
    chk = _Checker()
    chk.feed(html)
    assert not chk.errors and chk.stack == []
    assert out["png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_html_without_misses_says_so(tmp_path):
    out = write_report(_synthetic_run(tmp_path))
    html = out["html"].read_text()
    assert "No missed frames: every grid slot" in html
