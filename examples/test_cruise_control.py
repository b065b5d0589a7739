"""Tests of the sample controller against the bevhil plant, through bevhil's pytest plugin.

The ``bevhil_plant`` fixture starts the real plant in real time on a virtual CAN bus
(``--bevhil-interface socketcan --bevhil-channel vcan0`` runs the same tests on vcan);
the test plays the ECU.
"""

import pytest
from cruise_control import CruiseController


def speed_kmh(plant) -> float:
    st = plant.status("VehicleStatus")
    return st["VehicleSpeed"] if st else 0.0


def test_reaches_and_holds_the_set_speed(bevhil_plant):
    ctrl = CruiseController(set_kmh=20.0)
    bevhil_plant.run_controller(lambda p: ctrl.update(speed_kmh(p)), duration_s=8.0)
    assert speed_kmh(bevhil_plant) == pytest.approx(20.0, abs=1.0)
    assert bevhil_plant.status("PlantStatus")["PlantState"] == "Running"


def test_holds_speed_up_a_five_percent_grade(bevhil_plant):
    ctrl = CruiseController(set_kmh=15.0)
    bevhil_plant.run_controller(lambda p: ctrl.update(speed_kmh(p)), duration_s=4.0)
    bevhil_plant.set_grade(5.0)
    bevhil_plant.wait_for(lambda p: abs(p.status("VehicleStatus")["Grade"] - 5.0) < 0.05,
                          2.0, "the grade override")
    bevhil_plant.run_controller(lambda p: ctrl.update(speed_kmh(p)), duration_s=5.0)
    assert speed_kmh(bevhil_plant) == pytest.approx(15.0, abs=1.0)
    # holding speed uphill takes torque: about m g sin(a) R / G
    assert bevhil_plant.status("MotorStatus")["MotorTorque"] > 20.0


def test_plant_goes_to_safe_state_when_the_controller_stops(bevhil_plant):
    bevhil_plant.hold_command(torque_nm=30.0, duration_s=1.0)
    bevhil_plant.wait_for(lambda p: p.status("PlantStatus")["PlantState"] == "SafeState",
                          1.0, "SafeState after the commands stop")
    assert bevhil_plant.status("PlantStatus")["CommandTimeout"] == 1


def test_a_corrupted_frame_is_counted_and_ignored(bevhil_plant):
    bevhil_plant.hold_command(torque_nm=10.0, duration_s=0.3)
    bevhil_plant.inject_fault("checksum")
    bevhil_plant.hold_command(torque_nm=10.0, duration_s=0.2)
    assert bevhil_plant.counts()["BAD_CHECKSUM"] == 1


def test_the_recorded_trace_shows_the_run(bevhil_plant):
    ctrl = CruiseController(set_kmh=10.0)
    bevhil_plant.set_soc(50.0)
    bevhil_plant.run_controller(lambda p: ctrl.update(speed_kmh(p)), duration_s=3.0)
    bevhil_plant.stop()
    tr = bevhil_plant.trace()
    assert tr["vehicle_speed_m_s"].max() > 2.0
    assert tr["soc"][-1] < 0.5  # SOC set to 50 % through PlantControl, then discharged


# ---- the controller against injected faults (docs/faults.md): what a lying or silent BMS
# does to it. The faults run inside the plant's compiled cycle; the test only asks.

import time  # noqa: E402

from cruise_control import BatteryGuard  # noqa: E402


def guarded(plant, ctrl: CruiseController, guard: BatteryGuard, log: list):
    """One controller step with the battery guard: the torque it asks for, logged."""
    batt = plant.status("BatteryStatus")
    soc = batt["SOC"] if batt else None
    age = time.time() - batt["timestamp"] if batt else None
    ctrl.max_nm = guard.limit(70.0, soc, age)
    torque = ctrl.update(speed_kmh(plant))
    log.append((time.monotonic(), torque, soc))
    return torque


def test_a_battery_status_dropout_makes_the_controller_stop_asking_for_torque(bevhil_plant):
    ctrl, guard, log = CruiseController(set_kmh=20.0), BatteryGuard(), []
    bevhil_plant.run_controller(lambda p: guarded(p, ctrl, guard, log), duration_s=3.0)
    fault = bevhil_plant.fault("stop", message="BatteryStatus", duration_s=0.5)
    bevhil_plant.run_controller(lambda p: guarded(p, ctrl, guard, log), duration_s=1.5)
    # the dropout is one stale stretch; a host that holds the test's receive back for over
    # the guard's 50 ms adds short ones of its own (seen with both cores busy): the guard
    # is right to stop asking then too, so this counts at least one, and the run of zeros
    # below is the dropout's
    assert fault.ended and guard.stale_events >= 1
    t_on, t_off = fault.applied_s, fault.ended_s
    assert t_off - t_on == pytest.approx(0.5, abs=0.02)
    # while BatteryStatus was silent the controller asked for nothing, and before and after
    # it drove: 60 ms after the loss (the guard's 50 ms and a frame) to the end of the fault
    torques = [t for _, t, _ in log]
    zero_run = max(len(r) for r in "".join("0" if t == 0.0 else "1" for t in torques).split("1"))
    assert zero_run >= 40  # >= 0.4 s of 10 ms commands at zero torque
    assert torques[-1] > 0.0 and max(torques[:300]) > 20.0
    assert bevhil_plant.status("PlantStatus")["PlantState"] == "Running"


def test_a_stuck_soc_derates_the_controller(bevhil_plant):
    ctrl, guard, log = CruiseController(set_kmh=25.0), BatteryGuard(), []
    bevhil_plant.run_controller(lambda p: guarded(p, ctrl, guard, log), duration_s=3.0)
    with bevhil_plant.fault("stuck", message="BatteryStatus", signal="SOC", value=12.0):
        n0 = len(log)
        bevhil_plant.run_controller(lambda p: guarded(p, ctrl, guard, log), duration_s=2.0)
        during = log[n0 + 5:]
    # the pack is at 80 %, but the BMS says 12 %: the guard lets 20 % of the torque through
    assert all(soc == 12.0 for _, _, soc in during)
    assert max(t for _, t, _ in during) <= 0.2 * 70.0 + 1e-9
    bevhil_plant.run_controller(lambda p: guarded(p, ctrl, guard, log), duration_s=0.5)
    assert log[-1][2] > 75.0  # the true SOC is back once the fault is cleared
    assert [f["kind"] for f in bevhil_plant.faults] == ["stuck"]
