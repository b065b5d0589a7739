"""Closed loop over CAN equals offline (issue 6, part 2), in one process.

``bevhil run`` and ``bevhil ecu`` as two processes cannot share python-can's ``virtual``
bus (it is in-process only), so this runs the same two nodes in one process: the plant's
``HilLoop`` (1 kHz, hill-up terrain) on one end of a ``virtual`` channel, the reference
``EcuNode`` on its own thread on the other end, in real time (30 s). The ECU sees only the
bus. Compared with ``bevhil.simulate(cfg, "hill-up")`` (same PID, same 10 ms sample):
final SOC within 0.1 percentage point, speed trace within 0.2 m/s RMS.

The speed trace compared is the ECU's measured speed (MotorStatus) at its cycle times
against the offline vehicle speed at the same scenario times.
"""

from __future__ import annotations

import threading
import uuid

import can
import numpy as np

import bevhil
from bevhil.config import Config
from bevhil.ecu import EcuNode
from bevhil.rt.loop import HilLoop
from bevhil.rt.realtime import RealtimeRequest
from bevhil.sim.plant import Plant
from bevhil.sim.scenarios import get_scenario


def test_hill_up_over_the_virtual_bus_matches_offline(codec, tmp_path):
    cfg = Config()
    sc = get_scenario("hill-up", cfg.terrain.grade_index)
    channel = f"bevhil-closed-loop-{uuid.uuid4().hex}"
    plant_bus = can.Bus(interface="virtual", channel=channel)
    ecu_bus = can.Bus(interface="virtual", channel=channel)
    loop = HilLoop(cfg, plant_bus, plant=Plant(cfg, 1e-3, terrain=sc),
                   realtime=RealtimeRequest(freeze_gc=False))
    node = EcuNode(cfg, sc, ecu_bus, record_dir=tmp_path / "ecu",
                   start_timeout_s=60.0)
    loop.prepare()  # numba warm-up before the clock starts
    box: dict = {}
    ecu = threading.Thread(target=lambda: box.setdefault("summary", node.run()),
                           name="ecu", daemon=True)
    ecu.start()
    plant = threading.Thread(target=lambda: box.setdefault("loop", loop.run()),
                             name="plant", daemon=True)
    plant.start()
    try:
        ecu.join(120.0)
    finally:
        loop.request_stop("ECU finished")
        plant.join(10.0)
        plant_bus.shutdown()
        ecu_bus.shutdown()
    assert not ecu.is_alive()
    s = box["summary"]
    assert s.ok, s.error
    assert s.end_reason == "scenario end"
    res = box["loop"]
    assert res.command_reasons["OK"] == s.commands_sent
    assert all(n == 0 for r, n in res.command_reasons.items() if r != "OK")
    assert s.echoes > 0.5 * s.commands_sent

    off = bevhil.simulate(cfg, "hill-up")
    soc_off = 100.0 * off["soc"][-1]
    assert abs(s.final_soc_pct - soc_off) < 0.1, (s.final_soc_pct, soc_off)
    t = node.column("t_s")
    run = node.column("enable") == 1
    v_ecu = node.column("measured_speed_m_s")[run]
    v_off = np.interp(t[run], off["t_s"], off["vehicle_speed_m_s"])
    rms = float(np.sqrt(np.mean((v_ecu - v_off) ** 2)))
    assert rms < 0.2, rms
    assert (tmp_path / "ecu" / "ecu.csv").exists()
    print(f"closed loop: final SOC {s.final_soc_pct:.4f} % vs offline {soc_off:.4f} %; "
          f"speed RMS difference {rms:.4f} m/s; {s.line()}")

