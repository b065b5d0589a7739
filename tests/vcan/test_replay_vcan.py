"""Replay of a real bench run (issue 21): ``bevhil run`` on vcan0 (raw AF_CAN path) driven
by the scripted ECU process, with a command timeout, a PlantControl SetGrade, a fault
scenario (BatteryStatus stops for 0.3 s) and the plant process stopped twice (SIGSTOP) so
that the loop skips deadlines and catches the plant up;
then ``bevhil replay`` of its run folder gives the recorded trace and sent frames bit for
bit, and a one-byte change of a recorded command gives a divergence at its cycle.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time

import can
import pytest

from tests.vcan.conftest import CONFIG, ROOT, _env

pytestmark = pytest.mark.vcan


def _config(tmp_path):
    from bevhil.config.load import load_config, with_overrides
    from bevhil.replay.capture import config_toml

    cfg = with_overrides(load_config(CONFIG), control={"plant_control_enabled": True})
    p = tmp_path / "bench.toml"
    p.write_text(config_toml(cfg).replace(f"(from {CONFIG})", "(test)"))
    return p


def test_a_vcan_bench_run_replays_bit_for_bit(tmp_path, start_plant, start_ecu, observe):
    from bevhil.replay.engine import run_replay
    from bevhil.replay.load import load_record

    obs = observe("vcan0")
    faults = tmp_path / "faults.toml"  # a scenario: BatteryStatus stops for 0.3 s
    faults.write_text('[[fault]]\nat = 1.0\nduration = 0.3\nkind = "stop"\n'
                      'message = "BatteryStatus"\n')
    plant = start_plant("vcan0", "--config", str(_config(tmp_path)), "--faults", str(faults))
    plant.wait_up(obs)
    ecu = start_ecu("vcan0", 80.0)
    obs.wait_running(120.0, since=len(obs.frames), sim_s=0.5)
    # the plant stopped twice for 30 ms while commands flow: deadlines skipped, caught up
    for _ in range(2):
        os.kill(plant.proc.pid, signal.SIGSTOP)
        time.sleep(0.03)
        os.kill(plant.proc.pid, signal.SIGCONT)
        time.sleep(0.3)
    with can.Bus(interface="socketcan", channel="vcan0") as tester:
        import cantools

        db = cantools.database.load_file(ROOT / "dbc" / "bevhil.dbc")
        tester.send(can.Message(arbitration_id=0x180, is_extended_id=False,
                                data=db.encode_message("PlantControl", {
                                    "Command": 1, "GradeValue": 3.0, "SOCValue": 0.0})))
    time.sleep(0.3)
    ecu.stop()  # silence: the command timeout
    mark = len(obs.frames)
    obs.wait_for("SafeState after the ECU stopped",
                 lambda p: bool(p) and p[-1]["PlantState"] == 3, 30.0, since=mark)
    ecu2 = start_ecu("vcan0", 40.0)
    obs.wait_running(60.0, since=len(obs.frames), sim_s=0.3)
    ecu2.stop()
    assert plant.stop() == 0, plant.stderr()[-3000:]
    loop = plant.loop()
    assert loop["control_applied"]["SET_GRADE"] == 1, loop["control_reasons"]
    assert loop["skipped"] > 0
    assert plant.meta()["recording"]["loss"] is False

    rec = load_record(plant.run_dir)
    assert rec.skipped.sum() == loop["skipped"]
    rp, res, cmp = run_replay(plant.run_dir, out=tmp_path / "replayed")
    assert cmp.identical, cmp.divergence.text()
    assert rp.faults_loaded == 1  # the scenario's fault, re-applied at its cycles
    assert cmp.frames[0] == cmp.frames[1] > 500
    names = [e for ev in res.events for e in ev["events"]]
    assert "timeout" in names and "recovered" in names and "control:SET_GRADE" in names
    assert res.speed > 1.0  # faster than real time, even inside user-mode Linux

    # the CLI, and one changed command byte: a divergence at (or just after) its cycle
    out = subprocess.run([sys.executable, "-m", "bevhil", "replay", str(plant.run_dir),
                          "--out", str(tmp_path / "cli")], cwd=ROOT, env=_env(),
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and "identical:" in out.stdout, out.stdout + out.stderr
    from tests.replay.test_replay_host import _changed_copy

    k = _changed_copy(plant.run_dir, tmp_path / "changed")
    _, _, cmp2 = run_replay(tmp_path / "changed")
    assert not cmp2.identical and k <= cmp2.divergence.k <= k + 10, cmp2.divergence.text()
    shutil.rmtree(tmp_path / "changed")
