"""Export (issue 20, part 1): the FMU of `bevhil fmu` validated by fmpy, its interface, and
hill-up through it against `bevhil simulate` of the built-in plant."""

from __future__ import annotations

import fmpy
import numpy as np
import pytest
from fmpy.validation import validate_fmu

from bevhil import simulate
from bevhil.cli import main
from bevhil.config import load_config
from bevhil.fmi import variables as fv
from bevhil.fmi.plant import FmuPlant, prepare_python_slave
from bevhil.plant import indices as ix
from bevhil.sim.plant import Plant

from .conftest import PAPER, fmu_config


def fmpy_simulate(path, tmp_path, **kw):
    """fmpy.simulate_fmu on the FMU extracted into ``tmp_path``; a pythonfmu FMU runs in this
    interpreter, so its module is prepared as FmuPlant does (prepare_python_slave)."""
    where = tmp_path / f"x{len(list(tmp_path.iterdir()))}"
    fmpy.extract(str(path), str(where))
    prepare_python_slave(where)
    return fmpy.simulate_fmu(str(where), **kw)


def test_fmpy_validates_the_fmu(bevhil_fmu):
    assert validate_fmu(str(bevhil_fmu)) == []


def test_interface_inputs_outputs_parameters_with_units(bevhil_fmu):
    md = fmpy.read_model_description(str(bevhil_fmu))
    assert md.fmiVersion == "2.0" and md.coSimulation is not None
    assert md.modelExchange is None
    v = {x.name: x for x in md.modelVariables}
    assert {s.name for s in fv.OUTPUTS} <= {n for n, x in v.items() if x.causality == "output"}
    assert {s.name for s in fv.INPUTS} == {n for n, x in v.items() if x.causality == "input"}
    mass = v["vehicle.mass_kg"]
    assert (mass.causality, mass.variability, mass.unit, float(mass.start)) == (
        "parameter", "fixed", "kg", 1613.0)
    assert v["battery.cells_series"].type == "Integer" and v["battery.cells_series"].start == "74"
    assert v["vehicle.friction_brake"].type == "Boolean"
    assert v["terrain.grade_index"].start == "time"
    assert v["motor.rated_speed_rpm"].unit == "rpm"
    assert v["pack_voltage_v"].unit == "V" and v["motor_torque_nm"].unit == "N.m"
    assert v["mode"].type == "Integer" and v["grade_override"].type == "Boolean"
    assert md.defaultExperiment.stepSize == "0.001"
    # every parameter of the plant's config sections, each with a description
    params = [x for x in md.modelVariables if x.causality == "parameter"]
    assert len(params) == len(fv.parameters()) + 1  # + terrain
    assert all(x.description for x in params)


def test_fmpy_simulate_matches_the_plant_at_constant_torque(bevhil_fmu, tmp_path):
    """fmpy's own driver (no bevhil import code): 1 s at 40 N*m against Plant.step."""
    res = fmpy_simulate(bevhil_fmu, tmp_path, stop_time=1.0, step_size=1e-3,
                            output_interval=1e-3,
                            start_values={"mode": 1, "torque_request_nm": 40.0},
                            output=["soc", "vehicle_speed_m_s", "pack_current_a"])
    plant = Plant(load_config(PAPER), 1e-3)
    plant.command(ix.MODE_TORQUE, 40.0)
    for _ in range(1000):
        plant.step()
    assert res["time"][-1] == pytest.approx(1.0)
    assert res["soc"][-1] == pytest.approx(plant.soc, abs=1e-12)
    assert res["vehicle_speed_m_s"][-1] == pytest.approx(plant.y[ix.Y_SPEED], rel=1e-12)
    assert res["vehicle_speed_m_s"][-1] > 0.5  # it moved
    assert res["pack_current_a"][-1] == pytest.approx(plant.y[ix.Y_PACK_I], rel=1e-12)


def test_hill_up_through_the_fmu_matches_bevhil_simulate(bevhil_fmu, tmp_path):
    ref = simulate(PAPER, "hill-up")
    tr = simulate(fmu_config(tmp_path, bevhil_fmu), "hill-up")
    assert tr.completed and len(tr) == len(ref)
    assert tr.fmu_steps == len(ref) - 1  # every step was the FMU's
    # the same RK4 steps with the same held driver torque: equal to round-off growth
    assert tr["soc"][-1] == pytest.approx(ref["soc"][-1], abs=1e-6)
    assert tr["vehicle_speed_m_s"][-1] == pytest.approx(ref["vehicle_speed_m_s"][-1], abs=1e-6)
    assert np.max(np.abs(tr["vehicle_speed_m_s"] - ref["vehicle_speed_m_s"])) < 1e-3
    assert np.max(np.abs(tr["elevation_m"] - ref["elevation_m"])) < 1e-3
    assert tr["elevation_m"][-1] > 10.0  # the hill was there (terrain set from the scenario)
    assert abs(tr.energy_balance()["residual_rel"]) < 1e-6


def test_communication_step_not_a_whole_number_of_steps_is_discarded(bevhil_fmu):
    plant = FmuPlant(load_config(PAPER), 1.5e-3, bevhil_fmu)
    try:
        soc = plant.soc
        assert plant.step() is False  # fmi2Discard: the outputs stay
        assert plant.nonfinite_steps == 1 and plant.soc == soc
    finally:
        plant.close()


def test_parameters_set_through_fmi_change_the_plant(bevhil_fmu, tmp_path):
    heavy = fmpy_simulate(bevhil_fmu, tmp_path, stop_time=0.5, step_size=1e-3,
                              start_values={"mode": 1, "torque_request_nm": 40.0,
                                            "vehicle.mass_kg": 3226.0},
                              output=["vehicle_speed_m_s"])
    light = fmpy_simulate(bevhil_fmu, tmp_path, stop_time=0.5, step_size=1e-3,
                              start_values={"mode": 1, "torque_request_nm": 40.0},
                              output=["vehicle_speed_m_s"])
    ratio = light["vehicle_speed_m_s"][-1] / heavy["vehicle_speed_m_s"][-1]
    assert 1.9 < ratio < 2.05  # twice the mass, about half the speed (rotor inertia aside)


def test_cli_fmu_writes_a_valid_fmu(tmp_path, capsys):
    out = tmp_path / "car.fmu"
    assert main(["fmu", "--config", str(PAPER), "-o", str(out), "--terrain", "hill-up"]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    md = fmpy.read_model_description(str(out))
    assert md.coSimulation.modelIdentifier == "car"
    assert {v.name: v.start for v in md.modelVariables}["terrain"] == "hill-up"


def test_cli_fmu_bad_output_is_one_line(tmp_path, capsys):
    assert main(["fmu", "-o", str(tmp_path / "car.zip")]) == 2
    err = capsys.readouterr().err.strip()
    bad = tmp_path / "car.zip"
    assert err == f"error: -o {bad}: expected a file ending in .fmu, but got '.zip'"
