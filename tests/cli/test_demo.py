"""bevhil demo: plant and reference ECU live, in a shortened form, and every promised file."""

import json
import subprocess
import sys

import can
import pytest


def test_demo_short_run_produces_every_file(tmp_path):
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "bevhil", "demo", "--duration", "8", "--out",
                        str(out)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    for name in ("can.blf", "trace.csv", "timing.bin", "meta.json", "fig.png", "report.json",
                 "report.png", "report.html", "demo.json", "ecu/ecu.csv"):
        assert (out / name).stat().st_size > 0, name
    assert f"report: {out / 'report.html'}" in r.stdout
    demo = json.loads((out / "demo.json").read_text())
    assert demo["ecu"]["ok"] and demo["ecu"]["end_reason"] == "scenario end"
    # the live plant follows the offline one over the shortened cycle
    assert abs(demo["final_soc_hil"] - demo["final_soc_offline"]) < 1e-3
    assert demo["speed_rms_diff_m_s"] < 0.2
    with can.LogReader(str(out / "can.blf")) as reader:
        ids = {m.arbitration_id for m in reader}
    assert {0x100, 0x200, 0x210, 0x220, 0x300, 0x310} <= ids
    rep = json.loads((out / "report.json").read_text())
    assert rep["command_latency"]["echoed"] > 0


@pytest.mark.vcan
def test_demo_two_processes_over_vcan_matches_offline(tmp_path):
    """Issue 6: plant (bevhil run) and ECU as two processes over vcan0 run hill-up; final SOC
    within 0.1 percentage point and speed within 0.2 m/s RMS of bevhil simulate."""
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "bevhil", "demo", "--interface", "socketcan",
                        "--channel", "vcan0", "--out", str(out)], capture_output=True,
                       text=True, timeout=900)
    assert r.returncode == 0, r.stdout + r.stderr
    demo = json.loads((out / "demo.json").read_text())
    assert abs(demo["final_soc_hil"] - demo["final_soc_offline"]) < 1e-3, demo
    assert demo["speed_rms_diff_m_s"] < 0.2, demo
