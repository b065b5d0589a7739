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
