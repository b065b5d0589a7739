"""The reference ECU against a scripted fake plant (tests/ecu/conftest.py).

On python-can's ``virtual`` bus (wall clock) and on a synchronous fake bus under a manual
clock (deterministic timing). Asserts behaviour: frame contents, counters, tracking,
derating, exit paths; never wall-clock durations.
"""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from bevhil.config import Config
from bevhil.ecu import ECU_COLUMNS, EcuError, EcuNode, derate_factor
from bevhil.ecu.node import FAULT_FLAGS
from bevhil.sim.scenarios import Scenario

SAFE, FAULT = 3, 4  # PlantState values of the DBC


def short_scenario(v_top: float = 2.0, t_ramp: float = 0.4, duration: float = 1.0,
                   name: str = "short") -> Scenario:
    """Ramp 0 -> v_top in t_ramp, then hold; flat road."""
    return Scenario(name, duration, np.array([0.0, t_ramp, duration]),
                    np.array([0.0, v_top, v_top]), np.array([0.0, duration]), np.zeros(2))


def _node(cfg_or_none, scenario, bus, codec, **kw):
    """The node on bevhil's own mapping (``codec`` is the fake plant's, not the node's)."""
    return EcuNode(cfg_or_none or Config(), scenario, bus, **kw)


def _stop(th, n_frames: int) -> None:
    """Stop the plant thread once it has read ``n_frames`` MotorCommands (or after 2 s)."""
    import time

    end = time.monotonic() + 2.0
    while len(th.plant.commands) < n_frames and time.monotonic() < end:
        time.sleep(0.005)
    th.stop.set()
    th.join(5.0)


def _counters_ok(cmds) -> bool:
    counters = [int(c[4]) for c in cmds]
    return all((b - a) % 16 == 1 for a, b in zip(counters, counters[1:]))


# ---- on the virtual bus, wall clock --------------------------------------------------

def test_commands_valid_counters_and_disable_at_the_end(plant_thread, ecu_bus, codec,
                                                        tmp_path):
    th = plant_thread()
    sc = short_scenario(duration=0.6)
    node = _node(None, sc, ecu_bus, codec, record_dir=tmp_path / "rec")
    s = node.run()
    assert s.ok and s.exit_code == 0 and s.error is None, s.error
    assert s.end_reason == "scenario end"
    _stop(th, s.commands_sent)
    p = th.plant
    reasons = [r for _, r, _ in p.commands]
    assert reasons and all(r == "OK" for r in reasons)  # checksum and length valid
    cmds = p.ok_commands()
    assert _counters_ok(cmds)
    assert int(cmds[0][4]) == 0
    # one command per 10 ms period of the scenario (minus deadlines dropped on a stall),
    # then the disable frames
    n_cycles = round(0.6 / 0.01)
    assert len(cmds) == n_cycles - s.skipped_cycles + 5 == s.commands_sent
    run, tail = cmds[:-5], cmds[-5:]
    assert all(c[2] == 1 and c[3] == 1 for c in run)            # Torque, Enable 1
    assert all(c[3] == 0 and c[0] == 0.0 for c in tail)         # Enable 0, zero torque
    assert s.disable_frames == 5
    assert s.echoes > 0.5 * n_cycles and 0 <= s.echo_latency_mean_cycles <= 3
    assert s.final_soc_pct < s.initial_soc_pct                  # the fake pack discharged
    # the record
    rows = list(csv.DictReader(open(tmp_path / "rec" / "ecu.csv")))
    assert tuple(rows[0]) == ECU_COLUMNS
    assert len(rows) == s.commands_sent
    meta = json.loads((tmp_path / "rec" / "ecu-summary.json").read_text())
    assert meta["exit_code"] == 0 and meta["commands_sent"] == s.commands_sent
    line = s.line()
    assert "final SOC" in line and "RMS speed error" in line and "plant faults seen: none" \
        in line


def test_tracks_the_speed_ramp(plant_thread, ecu_bus, codec):
    th = plant_thread()
    sc = short_scenario(v_top=2.0, t_ramp=1.0, duration=2.0)  # 2 m/s^2: ~117 N*m
    node = _node(None, sc, ecu_bus, codec)
    s = node.run()
    assert s.ok, s.error
    v_des, v_meas = node.column("desired_speed_m_s"), node.column("measured_speed_m_s")
    t = node.column("t_s")
    end = (t > 1.6) & (t < 2.0)
    assert np.all(np.abs(v_meas[end] - 2.0) < 0.1)
    assert s.rms_speed_error_m_s < 0.15
    assert np.nanmax(np.abs(v_des - v_meas)) == pytest.approx(s.max_speed_error_m_s)
    assert s.derated_cycles == 0  # 3000 A limits
    assert th.plant.v == pytest.approx(2.0, abs=0.1)


def test_derates_to_keep_the_pack_current_within_max_discharge(plant_thread, ecu_bus,
                                                               codec):
    limit = 5.0  # A; the ramp to 4 m/s wants ~117 N*m at up to 112 rad/s: 44 A at 300 V
    th = plant_thread(max_dis=limit)
    sc = short_scenario(v_top=4.0, t_ramp=2.0, duration=2.5)
    node = _node(None, sc, ecu_bus, codec)
    s = node.run()
    assert s.ok, s.error
    _stop(th, s.commands_sent)
    assert s.derated_cycles > 10
    f = node.column("derate")
    assert np.nanmin(f) < 0.5
    i = np.array([c for t, c in th.plant.currents if t > 0.3])
    assert i.size > 100
    # within the limit but for the one-cycle transients of the linear prediction
    assert np.median(i) <= limit * 1.02
    assert np.quantile(i, 0.95) <= limit * 1.15
    t = node.column("t_s")
    late = (t > 0.5) & (node.column("enable") == 1)
    assert np.all(node.column("torque_request_nm")[late] < node.column("torque_pid_nm")[late])
    assert s.rms_speed_error_m_s > 0.3  # it could not follow: the limit wins over the cycle


def test_no_plant_is_an_error_with_a_clear_message(ecu_bus, codec):
    node = _node(None, short_scenario(), ecu_bus, codec, start_timeout_s=0.2)
    s = node.run()
    assert not s.ok and s.exit_code == 1
    assert s.error == ("plant: expected PlantStatus with PlantState Ready, Running or "
                       "SafeState within 0.2 s, but got no PlantStatus frame")
    assert s.commands_sent == 0
    with pytest.raises(EcuError, match="no PlantStatus frame"):
        s.raise_for_error()


def test_plant_safe_state_while_running_stops_the_ecu(plant_thread, ecu_bus, codec):
    th = plant_thread(force_state=lambda t: SAFE if t > 0.5 else None)
    node = _node(None, short_scenario(duration=3.0), ecu_bus, codec)
    s = node.run()
    assert not s.ok and s.end_reason == "plant safe state"
    assert s.error.startswith("plant: expected PlantState Running, but got SafeState at t = ")
    assert s.error.endswith("(flags: CommandTimeout)")
    assert s.scenario_time_s < 3.0
    assert s.disable_frames == 5  # still leaves the plant disabled
    _stop(th, s.commands_sent)
    assert th.plant.ok_commands()[-1][3] == 0


# ---- manual clock, synchronous fake bus: exact timing ---------------------------------

def test_absolute_deadlines_and_echo_latency_under_a_manual_clock(manual_rig, codec):
    bus, clock, plant = manual_rig()
    sc = short_scenario(duration=0.5)
    node = _node(None, sc, bus, codec, clock=clock)
    s = node.run()
    assert s.ok, s.error
    sends = [(t, m) for t, m in bus.sent]
    times = np.array([t for t, _ in sends])
    assert len(sends) == 50 + 5
    steps = np.diff(times[:50])
    assert np.allclose(steps, 0.01, atol=1e-9)                 # every 10 ms, on a grid
    t0 = times[0]
    assert np.allclose(times[:50], t0 + 0.01 * np.arange(50), atol=1e-9)  # due += period
    assert s.late_cycles == 0 and s.skipped_cycles == 0
    # the fake plant echoes at once; MotorStatus is sent at its own 10 ms phase, so each
    # command is seen in the next cycle's wait
    assert s.echoes == pytest.approx(len(sends) - 1, abs=1)
    assert s.echo_latency_max_cycles == 1 and s.echo_latency_mean_cycles == 1.0
    assert _counters_ok(plant.ok_commands())


def test_fault_before_start_is_an_error(manual_rig, codec):
    bus, clock, plant = manual_rig(force_state=lambda t: FAULT)
    s = _node(None, short_scenario(), bus, codec, clock=clock).run()
    assert s.error == ("plant: expected PlantState Ready, Running or SafeState before "
                       "starting, but got Fault")
    assert s.commands_sent == 0


def test_idle_plant_in_safe_state_is_engaged(manual_rig, codec):
    # a plant nobody commands reports SafeState (CommandTimeout): the ECU starts anyway,
    # the plant recovers on its commands, and the idle CommandTimeout is not a fault
    bus, clock, plant = manual_rig()
    plant.state = SAFE
    plant.last_cmd = -1e9
    s = _node(None, short_scenario(duration=0.5), bus, codec, clock=clock).run()
    assert s.ok, s.error
    assert s.plant_states_seen.get("SafeState", 0) >= 1
    assert s.plant_faults.get("CommandTimeout", 0) == 0


def test_plant_that_never_runs_is_an_error(manual_rig, codec):
    bus, clock, plant = manual_rig(force_state=lambda t: SAFE if t > 0.05 else None)
    s = _node(None, short_scenario(duration=3.0), bus, codec, clock=clock,
              engage_timeout_s=0.5).run()
    # Running is first reported at 0.1 s? no: SafeState is forced from 0.05 s on
    assert not s.ok
    assert s.error == ("plant: expected PlantState Running within 0.5 s of the first "
                       "MotorCommand, but got SafeState")


def test_plant_that_goes_silent_is_an_error(manual_rig, codec):
    bus, clock, plant = manual_rig()
    node = _node(None, short_scenario(duration=3.0), bus, codec, clock=clock,
                 lost_timeout_s=0.3)
    real_next = plant.next_frame_time
    plant.next_frame_time = lambda: (real_next() if plant.t < 0.5 else math.inf)
    s = node.run()
    assert not s.ok and s.end_reason == "plant lost"
    assert "expected PlantStatus every 100 ms, but got none for" in s.error


def test_stop_event_ends_early_without_error(manual_rig, codec):
    import threading

    bus, clock, plant = manual_rig()
    stop = threading.Event()
    node = _node(None, short_scenario(duration=3.0), bus, codec, clock=clock)
    orig = bus.send

    def send(msg, timeout=None):
        orig(msg, timeout)
        if len(bus.sent) == 20:
            stop.set()

    bus.send = send
    s = node.run(stop)
    assert s.ok and s.end_reason == "stopped"
    assert s.commands_sent == 20 + 5


def test_summary_counts_plant_fault_flags(manual_rig, codec):
    bus, clock, plant = manual_rig()
    enc = plant._encode

    def encode(name):
        fid, data = enc(name)
        if name == "PlantStatus" and plant.t > 0.2:
            data = bytearray(data)
            data[1] |= 0x01  # Overrun (bit 8)
        return fid, bytes(data)

    plant._encode = encode
    s = _node(None, short_scenario(duration=0.6), bus, codec, clock=clock).run()
    assert s.ok
    assert s.plant_faults.get("Overrun", 0) >= 3
    assert set(s.plant_faults) <= set(FAULT_FLAGS)
    assert "Overrun" in s.line()


# ---- the derating rule ---------------------------------------------------------------

@pytest.mark.parametrize("t_req, i, t_meas, dis, chg, expected", [
    (100.0, 50.0, 100.0, 200.0, 100.0, 1.0),       # within the limit
    (100.0, 50.0, 100.0, 25.0, 100.0, 0.5),        # predicted 50 A, 25 A allowed
    (200.0, 50.0, 100.0, 50.0, 100.0, 0.5),        # more torque asked: predicted 100 A
    (-100.0, -80.0, -100.0, 200.0, 40.0, 0.5),     # regeneration against MaxChargeCurrent
    (100.0, 50.0, 100.0, 0.0, 100.0, 0.0),         # no discharge allowed
    (100.0, 50.0, 100.0, math.nan, math.nan, 1.0),  # no BatteryLimits yet
    (100.0, math.nan, 100.0, 10.0, 10.0, 1.0),     # no BatteryStatus yet
    (100.0, 20.0, 0.0, 10.0, 10.0, 0.5),           # ratio untrusted: measured current rules
    (50.0, 0.5, 50.0, 10.0, 10.0, 1.0),            # tiny current: no prediction
])
def test_derate_factor(t_req, i, t_meas, dis, chg, expected):
    assert derate_factor(t_req, i, t_meas, dis, chg) == pytest.approx(expected)


# ---- CLI -----------------------------------------------------------------------------

def test_cli_no_plant_exits_non_zero_with_one_line(channel, capsys):
    from bevhil.cli import main

    rc = main(["ecu", "--interface", "virtual", "--channel", channel,
               "--start-timeout", "0.2"])
    out, err = capsys.readouterr()
    assert rc == 2
    assert err.strip().splitlines() == [
        "error: plant: expected PlantStatus with PlantState Ready, Running or SafeState "
        "within 0.2 s, but got no PlantStatus frame"]


def test_cli_runs_a_scenario_and_exits_0(plant_thread, channel, capsys, tmp_path,
                                         monkeypatch):
    import bevhil.sim.scenarios as scenarios

    monkeypatch.setattr(scenarios, "get_scenario",
                        lambda name, gi="time": short_scenario(duration=0.5, name=name))
    plant_thread()
    from bevhil.cli import main

    rc = main(["ecu", "--interface", "virtual", "--channel", channel, "--scenario", "hard",
               "--record", str(tmp_path / "rec")])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert out.startswith("hard: scenario end at t = 0.50 s; final SOC ")
    assert (tmp_path / "rec" / "ecu.csv").exists()
