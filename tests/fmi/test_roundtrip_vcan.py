"""Round trip (issue 20, part 3): bevhil's plant exported as an FMU, run through the import
path (`bevhil run` with ``[plant] fmu``, a process of its own on vcan0, python-can
socketcan) against the reference ECU (EcuNode on its own socket in this process),
reproduces the built-in plant's closed loop: the ECU's final SOC within 0.1 percentage
point of ``bevhil simulate`` of hill-up, its measured speed within 0.2 m/s RMS (the
tolerances of tests/ecu/test_closed_loop.py for the built-in plant). 30 s in real time.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import can
import numpy as np
import pytest

import bevhil
from bevhil.config import load_config
from bevhil.ecu import EcuNode

from .conftest import PAPER, REPO, fmu_config

pytestmark = pytest.mark.vcan


def test_exported_fmu_on_vcan_reproduces_the_built_in_closed_loop(bevhil_fmu, tmp_path):
    # inside user-mode Linux a system call costs about 31 us and the ECU shares the guest's
    # CPU: the loop runs at 500 Hz (the FMU steps 2 ms, two of its 1 ms RK4 steps) and
    # tolerates 0.5 s without a command (a stall of the guest is no ECU silence)
    cfg_path = fmu_config(tmp_path, bevhil_fmu, loop="rate_hz = 500\ncommand_timeout_s = 0.5\n")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO / "src"), env.get("PYTHONPATH")]))
    env.pop("NOTIFY_SOCKET", None)
    run_dir = tmp_path / "run"
    plant = subprocess.Popen(
        [sys.executable, "-m", "bevhil", "run", "--config", str(cfg_path), "--scenario",
         "hill-up", "--interface", "socketcan", "--channel", "vcan0", "--duration", "120",
         "--record", str(run_dir)], cwd=REPO, env=env, stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    cfg = load_config(PAPER)
    try:
        with can.Bus(interface="socketcan", channel="vcan0") as bus:
            node = EcuNode(cfg, "hill-up", bus, record_dir=tmp_path / "ecu",
                           start_timeout_s=120.0)
            s = node.run()
    finally:
        if plant.poll() is None:
            plant.send_signal(signal.SIGTERM)
        out, err = plant.communicate(timeout=60)
    assert plant.returncode == 0, err[-3000:]
    assert s.ok, (s.error, err[-3000:])
    assert s.end_reason == "scenario end"
    off = bevhil.simulate(PAPER, "hill-up")  # the built-in plant
    soc_off = 100.0 * off["soc"][-1]
    assert abs(s.final_soc_pct - soc_off) < 0.1, (s.final_soc_pct, soc_off)
    t = node.column("t_s")
    run = node.column("enable") == 1
    v = node.column("measured_speed_m_s")[run]
    v_off = np.interp(t[run], off["t_s"], off["vehicle_speed_m_s"])
    rms = float(np.sqrt(np.mean((v - v_off) ** 2)))
    assert rms < 0.2, rms
    # the same recording and counters as with the built-in plant
    meta = json.loads((run_dir / "meta.json").read_text())
    assert meta["loop"]["command_reasons"]["OK"] == s.commands_sent
    assert meta["config"]["plant"]["fmu"] == str(bevhil_fmu)
    assert meta["plant"] == {"fmu": str(bevhil_fmu), "stepped_from_python": True}
    assert (run_dir / "trace.csv").stat().st_size > 0
    print(f"FMU round trip: final SOC {s.final_soc_pct:.4f} % vs built-in offline "
          f"{soc_off:.4f} %; speed RMS {rms:.4f} m/s; overruns "
          f"{meta['loop']['overruns']}, skipped {meta['loop']['skipped']}")
