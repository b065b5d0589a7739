"""The evidence of faults in a recorded run (issue 17, part 5): events.jsonl, meta.json,
report.json/html/png and ``bevhil report``'s listing."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from bevhil.reports.runreport import write_report
from bevhil.testing.harness import PlantHarness

ROOT = Path(__file__).resolve().parents[2]


def test_a_recorded_run_shows_its_faults(tmp_path):
    run_dir = tmp_path / "run"
    with PlantHarness(interface="pair", record_dir=run_dir) as h:
        h.hold_command(20.0, 0.3)
        h.fault("stop", message="BatteryStatus", duration_s=0.2)
        h.hold_command(20.0, 0.4)
        with h.fault("stuck", message="BatteryStatus", signal="SOC", value=42.0):
            h.hold_command(20.0, 0.3)
        h.fault("contactor_open")  # still active when the run ends
        h.hold_command(20.0, 0.2)
    events = [json.loads(x) for x in (run_dir / "events.jsonl").read_text().splitlines()]
    fe = [e["fault"] for e in events if "fault" in e]
    assert [(f["id"], f["event"]) for f in fe] == [
        (1, "applied"), (1, "ended"), (2, "applied"), (2, "cleared"), (3, "applied")]
    assert fe[1]["cycle"] - fe[0]["cycle"] == 200  # 0.2 s at 1 kHz
    assert all(e["source"] == "bevhil.faults" for e in events if "fault" in e)
    # each once: the log line of an event is not recorded a second time
    assert sum("fault 1 applied" in e["message"] for e in events) == 1
    meta = json.loads((run_dir / "meta.json").read_text())
    faults = meta["loop"]["faults"]
    assert [(f["kind"], f["end"]) for f in faults] == [("stop", "ended"), ("stuck", "cleared"),
                                                       ("contactor_open", None)]
    out = write_report(run_dir)
    rep = json.loads(out["json"].read_text())
    assert [f["kind"] for f in rep["faults"]] == ["stop", "stuck", "contactor_open"]
    assert rep["faults"][2]["ended_s"] is None
    # the missed-frames analysis sees the stop as missed BatteryStatus slots at that time
    batt = next(m for m in rep["messages"] if m.get("name") == "BatteryStatus")
    assert 18 <= batt["missed"]["count"] <= 22
    on = rep["faults"][0]["applied_s"]
    assert any(abs(r["at_s"] - on) < 0.05 for r in batt["missed"]["runs"])
    page = out["html"].read_text()
    assert "Injected faults" in page and "BatteryStatus.SOC" in page and "active at the end" in page
    assert out["png"].stat().st_size > 10_000
    cli = subprocess.run([sys.executable, "-m", "bevhil", "report", str(run_dir)], cwd=ROOT,
                         capture_output=True, text=True, timeout=120,
                         env={"PYTHONPATH": str(ROOT / "src"), "PATH": "/usr/bin:/bin"})
    assert cli.returncode == 0, cli.stderr
    assert "3 faults injected:" in cli.stdout
    assert "stuck BatteryStatus.SOC (value=42.0)" in cli.stdout
    assert "contactor_open plant" in cli.stdout and "active at the end" in cli.stdout
