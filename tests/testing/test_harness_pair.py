"""PlantHarness(interface="pair"): the plant on the compiled raw path over an in-process
AF_UNIX pair, its test and client buses python-can virtual buses bridged to the pair."""

from __future__ import annotations

import time

from bevhil.config import Config
from bevhil.demorun import DEMO_FIFO_PRIORITY, _demo_scheduling, _has_sys_nice
from bevhil.testing.harness import PlantHarness


def test_pair_harness_runs_the_raw_path_and_bridges_every_client():
    with PlantHarness(interface="pair") as h:
        assert h.loop.raw
        ecu = h.open_client_bus()
        try:
            h.wait_for(lambda hh: hh.status("BatteryStatus") is not None, 5.0, "BatteryStatus")
            t_end = time.monotonic() + 1.0
            while time.monotonic() < t_end:
                h.send_command(60.0)
                time.sleep(0.01)
            h.wait_for(lambda hh: hh.outputs()["motor_torque"] == 60.0, 2.0, "torque 60 N m")
            got = {ecu.recv(1.0).arbitration_id for _ in range(50)}  # the second client too
        finally:
            ecu.shutdown()
        res = h.stop()
    assert {0x200, 0x210} <= got
    assert res.command_reasons["OK"] >= 50 and res.final_state == "RUNNING"
    assert res.bus_faults == 0 and res.tx_errors == 0


def test_the_demo_asks_for_fifo_only_where_it_may():
    cfg = _demo_scheduling(Config())
    want = DEMO_FIFO_PRIORITY if _has_sys_nice() else None
    if want is not None:
        assert cfg.loop.sched_fifo_priority == want
    from bevhil.config import with_overrides

    own = with_overrides(Config(), loop={"sched_fifo_priority": 10})
    assert _demo_scheduling(own).loop.sched_fifo_priority == 10  # the config's choice stays
