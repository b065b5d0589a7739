"""Fault injection on vcan0 with separate processes (issue 17): ``bevhil run`` with a fault
scenario and its control socket, the reference ECU, ``bevhil fault`` as the attended bench's
client, and the test's own socketcan observer; frames decoded with cantools. Afterwards the
run folder's events and ``bevhil report`` list every fault."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import cantools
import numpy as np
import pytest

pytestmark = pytest.mark.vcan

ROOT = Path(__file__).resolve().parents[2]
DB = cantools.database.load_file(str(ROOT / "dbc" / "bevhil.dbc"))
BATT, VEH = 0x210, 0x220


def _bevhil(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    import os

    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT / "src")
    return subprocess.run([sys.executable, "-m", "bevhil", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


def _decoded(obs, fid, since=0):
    return [(m.timestamp, DB.decode_message(fid, bytes(m.data)))
            for m in obs.frames[since:] if m.arbitration_id == fid]


def test_scenario_and_control_socket_on_vcan(tmp_path, start_plant, start_ecu, observe):
    scenario = tmp_path / "faults.toml"
    scenario.write_text('[[fault]]\nat = 6.0\nduration = 0.5\nkind = "stop"\n'
                        'message = "BatteryStatus"\n')
    sock = tmp_path / "faults.sock"
    obs = observe("vcan0")
    plant = start_plant("vcan0", "--faults", str(scenario), "--fault-socket", str(sock))
    plant.wait_up(obs)
    ecu = start_ecu("vcan0", 30.0)
    obs.wait_running(120.0, since=len(obs.frames), sim_s=0.3)
    # the scenario's stop: a gap of 0.5 s in BatteryStatus, nothing else missing
    t_end = time.monotonic() + 60.0
    while not any(e.get("fault", {}).get("event") == "ended" for e in _events(plant.run_dir)):
        assert time.monotonic() < t_end, plant.stderr()[-2000:]
        time.sleep(0.2)
    # the attended bench: SOC stuck at 42 % through the socket, for 1 s
    mark = len(obs.frames)
    r = _bevhil("fault", "--socket", str(sock), "apply", "stuck", "message=BatteryStatus",
                "signal=SOC", "value=42", "duration=1")
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("fault 2 applied")
    bad = _bevhil("fault", "--socket", str(sock), "apply", "stuck", "message=Nope")
    assert bad.returncode == 2 and "message: expected a transmitted message" in bad.stderr
    time.sleep(1.5)
    soc = [(t, d["SOC"]) for t, d in _decoded(obs, BATT, mark)]
    stuck = [t for t, v in soc if v == 42.0]
    assert len(stuck) >= 80, soc[:5]  # 1 s of 10 ms frames (some at the edges)
    assert stuck[-1] - stuck[0] == pytest.approx(1.0, abs=0.1)
    assert soc[-1][1] > 75.0  # the true SOC again
    listed = _bevhil("fault", "--socket", str(sock), "--json", "list")
    assert listed.returncode == 0, listed.stderr
    assert [f["kind"] for f in json.loads(listed.stdout)] == ["stop", "stuck"]
    ecu.stop()
    assert plant.stop() == 0, plant.stderr()[-3000:]
    # the scenario's gap on the wire (the run's CAN log has it too)
    ts = np.array([t for t, _ in _decoded(obs, BATT)])
    gaps = np.diff(ts)
    assert 0.45 <= gaps.max() <= 0.7
    assert np.sum(gaps > 0.1) == 1
    loop = plant.loop()
    kinds = [(f["kind"], f["end"]) for f in loop["faults"]]
    assert kinds == [("stop", "ended"), ("stuck", "ended")]
    rep = _bevhil("report", str(plant.run_dir))
    assert rep.returncode == 0, rep.stderr
    assert "2 faults injected" in rep.stdout
    assert "stop BatteryStatus" in rep.stdout and "stuck BatteryStatus.SOC" in rep.stdout
    report = json.loads((plant.run_dir / "report.json").read_text())
    assert [f["kind"] for f in report["faults"]] == ["stop", "stuck"]


def _events(run_dir: Path) -> list[dict]:
    p = run_dir / "events.jsonl"
    if not p.exists():
        return []
    out = []
    for line in p.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            pass
    return out


MOTOR, PSTAT = 0x200, 0x310


def _window(obs, fid, t0, t1):
    return [m for m in list(obs.frames) if m.arbitration_id == fid and t0 <= m.timestamp <= t1]


def _vals(obs, fid, sig, t0, t1):
    return np.array([DB.decode_message(fid, bytes(m.data), decode_choices=False)[sig]
                     for m in _window(obs, fid, t0, t1)])


def test_one_fault_of_each_family_between_processes(tmp_path, start_plant, start_ecu, observe):
    """Signal, message, rx and plant faults applied through the control socket of a
    separate ``bevhil run`` process on vcan0 while the ECU process drives it; the frames
    the test's own socket saw during each fault, decoded with cantools."""
    from bevhil.faults.server import request

    sock = tmp_path / "faults.sock"
    obs = observe("vcan0")
    plant = start_plant("vcan0", "--fault-socket", str(sock))
    plant.wait_up(obs)
    ecu = start_ecu("vcan0", 40.0)
    obs.wait_running(120.0, since=len(obs.frames), sim_s=0.5)

    def during(spec, hold=0.8):
        """Apply *spec* for 0.6 s; the window well inside it (wall clock, s)."""
        t = time.time()
        request(sock, {"op": "apply", "fault": {**spec, "duration": 0.6}})
        time.sleep(hold)
        return t + 0.15, t + 0.5

    w = during({"kind": "offset", "message": "VehicleStatus", "signal": "Grade", "offset": 4.5})
    g = _vals(obs, VEH, "Grade", *w)
    assert g.size >= 10 and np.all(g == 4.5)
    w = during({"kind": "drop_every", "message": "MotorStatus", "every": 2})
    n_motor, n_batt = len(_window(obs, MOTOR, *w)), len(_window(obs, BATT, *w))
    assert n_batt >= 20 and abs(n_motor - n_batt / 2) <= 3
    w = during({"kind": "duplicate", "message": "BatteryStatus"})
    assert len(_window(obs, BATT, *w)) >= 1.6 * len(_window(obs, MOTOR, *w))
    w = during({"kind": "ignore", "message": "MotorCommand"})
    st = _vals(obs, PSTAT, "PlantState", w[0], w[1] + 0.1)
    assert 3 in st  # SafeState: the command timed out although the ECU process kept sending
    w = during({"kind": "contactor_open"})
    cur = _vals(obs, BATT, "PackCurrent", *w)
    assert cur.size >= 20 and np.all(cur == 0.0)
    time.sleep(0.5)
    assert _vals(obs, PSTAT, "PlantState", time.time() - 0.3, time.time())[-1] == 2  # Running
    ecu.stop()
    assert plant.stop() == 0, plant.stderr()[-3000:]
    faults = plant.loop()["faults"]
    assert [(f["kind"], f["end"]) for f in faults] == [
        ("offset", "ended"), ("drop_every", "ended"), ("duplicate", "ended"), ("ignore", "ended"),
        ("contactor_open", "ended")]
    assert plant.loop()["fault_effects"]["rx_ignored"] >= 30
