"""Import (issue 20, part 2): the FMU mapping checked against the FMU's model description
with one-line errors, a mapping file with parameters, and the CLI's errors."""

from __future__ import annotations

import pytest

from bevhil import simulate
from bevhil.cli import main
from bevhil.config import load_config, with_overrides
from bevhil.errors import ConfigError, FmuError
from bevhil.fmi.mapping import load_fmu_mapping, mapping_from_dict, read_model_description

from .conftest import PAPER, fmu_config


@pytest.fixture(scope="module")
def md(bevhil_fmu):
    return read_model_description(bevhil_fmu)


BASE = {"inputs": {"torque_request_nm": "torque_request_nm", "mode": "mode"},
        "outputs": {"soc": "soc", "vehicle_speed_m_s": "vehicle_speed_m_s"}}


@pytest.mark.parametrize("change, message", [
    ({"extra": {}}, "m.toml: extra: expected one of the tables inputs, outputs, parameters, "
                    "but got an unknown table"),
    ({"outputs": {"soc": "soc", "vehicle_speed_m_s": "vehicle_speed_m_s", "rpm": "x"}},
     "m.toml: outputs.rpm: expected one of the plant's outputs (soc, pack_voltage_v, "),
    ({"outputs": {"soc": "no.such", "vehicle_speed_m_s": "vehicle_speed_m_s"}},
     'm.toml: outputs.soc: expected the name of a variable of the FMU, but got "no.such"'),
    ({"outputs": {"soc": "torque_request_nm", "vehicle_speed_m_s": "vehicle_speed_m_s"}},
     "m.toml: outputs.soc: expected an FMU variable of causality output or local, but "
     "'torque_request_nm' is input"),
    ({"inputs": {"torque_request_nm": "terrain"}},
     "m.toml: inputs.torque_request_nm: expected an FMU variable of causality input, but "
     "'terrain' is parameter"),
    ({"outputs": {"soc": "soc"}},
     "m.toml: outputs.vehicle_speed_m_s: expected the FMU variable of the plant output "
     "vehicle_speed_m_s, but none is mapped"),
    ({"inputs": {"mode": "mode"}},
     "m.toml: inputs: expected the FMU variable of torque_request_nm or speed_request_rad_s, "
     "but neither is mapped"),
    ({"inputs": {"torque_request_nm": "grade_override"}},
     "m.toml: inputs.torque_request_nm: expected a Real FMU variable, but 'grade_override' "
     "is Boolean"),
    ({"parameters": {"vehicle.mass_kg": "heavy"}},
     'm.toml: parameters.vehicle.mass_kg: expected a Real value, but got "heavy"'),
    ({"parameters": {"soc": 0.5}},
     "m.toml: parameters.soc: expected a parameter of the FMU, but got causality output"),
    ({"parameters": {"nope": 1}},
     "m.toml: parameters.nope: expected a parameter of the FMU, but got no such variable"),
])
def test_mapping_errors_are_one_line(md, change, message):
    data = {**BASE, **change}
    with pytest.raises(ConfigError) as exc:
        mapping_from_dict(data, md, "m.toml")
    text = str(exc.value)
    assert "\n" not in text
    assert text.startswith(message)


def test_a_mapping_file_with_a_parameter_runs_that_plant(bevhil_fmu, tmp_path):
    (tmp_path / "fmu.mapping.toml").write_text(
        '[inputs]\ntorque_request_nm = "torque_request_nm"\nmode = "mode"\n'
        'terrain_clock = "terrain_clock"\n'
        '[outputs]\nsoc = "soc"\nvehicle_speed_m_s = "vehicle_speed_m_s"\n'
        'motor_speed_rad_s = "motor_speed_rad_s"\npack_current_a = "pack_current_a"\n'
        '[parameters]\n"vehicle.mass_kg" = 1800.0\n')
    cfg = fmu_config(tmp_path, bevhil_fmu, 'fmu_mapping = "fmu.mapping.toml"\n')
    m = load_fmu_mapping(load_config(cfg), bevhil_fmu)
    assert set(m.outputs) == {"soc", "vehicle_speed_m_s", "motor_speed_rad_s", "pack_current_a"}
    tr = simulate(cfg, "hard")
    ref = simulate(with_overrides(load_config(PAPER), vehicle={"mass_kg": 1800.0}), "hard")
    assert tr["soc"][-1] == pytest.approx(ref["soc"][-1], abs=1e-6)
    assert tr["vehicle_speed_m_s"][-1] == pytest.approx(ref["vehicle_speed_m_s"][-1], abs=1e-5)
    assert (tr["pack_voltage_v"] == 0.0).all()  # not mapped: reads 0


def test_not_an_fmu_and_a_missing_fmu_are_one_line(tmp_path, capsys):
    bad = tmp_path / "x.fmu"
    bad.write_text("not a zip")
    with pytest.raises(FmuError, match=r"x.fmu: expected a valid FMU, but got: "):
        read_model_description(bad)
    cfg = fmu_config(tmp_path, tmp_path / "missing.fmu")
    assert main(["simulate", "--config", str(cfg), "--scenario", "hard",
                 "--out", str(tmp_path / "t.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {cfg}: plant.fmu: expected an existing "
                                               f"file, but '{tmp_path / 'missing.fmu'}' is not in")


def test_scenarios_that_change_the_config_need_the_built_in_plant(bevhil_fmu, tmp_path):
    cfg = fmu_config(tmp_path, bevhil_fmu)
    with pytest.raises(ConfigError, match="pulse-discharge changes it"):
        simulate(cfg, "pulse-discharge")
    with pytest.raises(ConfigError, match="expected no initial_soc with an FMU plant"):
        simulate(cfg, "hard", initial_soc=0.5)


def test_check_config_accepts_the_plant_section(bevhil_fmu, tmp_path, capsys):
    cfg = fmu_config(tmp_path, bevhil_fmu)
    assert load_config(cfg).plant.fmu == str(bevhil_fmu)
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant]\nfmu = 3\n")
    with pytest.raises(ConfigError, match=r"bad.toml: plant.fmu: expected a string, but got 3"):
        load_config(bad)
