"""Configuration loading: every field validated, unknown keys rejected, exact messages."""

import subprocess
import sys
from pathlib import Path

import pytest

from bevhil.config import Config, config_from_dict, load_config, to_dict
from bevhil.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]


def test_shipped_configs_load():
    paper = load_config(ROOT / "configs/paper-2010.toml")
    real = load_config(ROOT / "configs/bev-realistic.toml")
    assert paper.battery.cells_series == 74 and paper.battery.cells_parallel == 8
    assert paper.motor.resistance_ohm == 0.0175 and paper.motor.inductance_h == 13e-6
    assert paper.vehicle.mass_kg == 1613.0 and paper.vehicle.gear_ratio == 9.0
    assert paper.converter.loss_constant_w == 0.0 and not paper.limits.enabled
    assert real.limits.enabled and real.vehicle.drag_area_m2 > 0
    assert real.vehicle.rolling_resistance > 0 and real.converter.loss_quadratic_w_per_a2 > 0
    # same car
    assert real.motor == paper.motor and real.vehicle.mass_kg == paper.vehicle.mass_kg


def test_defaults_are_the_paper_car():
    paper = load_config(ROOT / "configs/paper-2010.toml")
    assert to_dict(Config()) == to_dict(paper)


def test_config_objects_are_frozen():
    cfg = Config()
    with pytest.raises(AttributeError):
        cfg.vehicle.mass_kg = 1.0  # type: ignore[misc]


def _write(tmp_path, text):
    p = tmp_path / "x.toml"
    p.write_text(text)
    return p


CASES = [
    ("[vehicle]\nmass_kg = -3\n", "vehicle.mass_kg: expected a number > 0, but got -3"),
    ("[vehicle]\nmass_kg = \"heavy\"\n",
     'vehicle.mass_kg: expected a number > 0, but got "heavy"'),
    ("[vehicle]\nmass_kg = true\n", "vehicle.mass_kg: expected a number > 0, but got true"),
    ("[vehicle]\nmass_kg = nan\n", "vehicle.mass_kg: expected a number > 0, but got nan"),
    ("[vehicle]\nmass_kg = inf\n", "vehicle.mass_kg: expected a number > 0, but got inf"),
    ("[battery]\ncells_series = 7.5\n",
     "battery.cells_series: expected an integer >= 1 and <= 1000, but got 7.5"),
    ("[battery]\ninitial_soc = 1.5\n",
     "battery.initial_soc: expected a number >= 0 and <= 1, but got 1.5"),
    ("[battery]\nsoc_min = 0.5\ninitial_soc = 0.3\n",
     "battery.initial_soc: expected a number in [battery.soc_min, battery.soc_max] = "
     "[0.5, 1.0], but got 0.3"),
    ("[battery]\ncell_voltage_min_v = 4.0\ncell_voltage_max_v = 3.5\n",
     "battery.cell_voltage_max_v: expected a number > battery.cell_voltage_min_v (4.0), "
     "but got 3.5"),
    ("[motor]\nrated_voltage_v = 1.0\n",
     "motor.rated_voltage_v: expected a number > resistance_ohm * rated_current_a (1.68 V) "
     "so that the motor constant is > 0, but got 1.0"),
    ("[motor]\npeak_current_a = 50\n",
     "motor.peak_current_a: expected a number >= motor.rated_current_a (96.0), but got 50.0"),
    ("[terrain]\ngrade_index = \"space\"\n",
     'terrain.grade_index: expected one of "time", "distance", but got "space"'),
    ("[limits]\nenabled = 1\n", "limits.enabled: expected true or false, but got 1"),
    ("[loop]\nrate_hz = 50\n", "loop.rate_hz: expected a number >= 100 and <= 10000, but got 50"),
    ("[loop]\ncpu_affinity = [0, -1]\n",
     "loop.cpu_affinity: expected a list of integers >= 0, but got [0, -1]"),
    ("[vehicle]\nfriction_brake = true\n",
     "vehicle.max_brake_force_n: expected a number > 0 when vehicle.friction_brake = true, "
     "but got 0.0"),
    ("vehicle = 3\n", "vehicle: expected a table, but got 3"),
]


@pytest.mark.parametrize("text,message", CASES)
def test_bad_values_name_file_key_expected_and_got(tmp_path, text, message):
    p = _write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_config(p)
    assert str(err.value) == f"{p}: {message}"


def test_unknown_key_is_an_error(tmp_path):
    p = _write(tmp_path, "[vehicle]\nmas_kg = 1500\n")
    with pytest.raises(ConfigError) as err:
        load_config(p)
    assert str(err.value) == (
        f"{p}: vehicle.mas_kg: expected one of the known keys (air_density_kg_m3, drag_area_m2, "
        "friction_brake, gear_ratio, gravity_m_s2, mass_kg, max_brake_force_n, "
        "rolling_resistance, sign_smoothing_speed_m_s, tire_radius_m), but got an unknown key")


def test_unknown_section_is_an_error(tmp_path):
    p = _write(tmp_path, "[vehicel]\nmass_kg = 1500\n")
    with pytest.raises(ConfigError) as err:
        load_config(p)
    assert str(err.value).startswith(f"{p}: vehicel: expected one of the known sections (")
    assert str(err.value).endswith("), but got an unknown section")


def test_unparseable_toml(tmp_path):
    p = _write(tmp_path, "[vehicle\nmass_kg = 1\n")
    with pytest.raises(ConfigError) as err:
        load_config(p)
    assert str(err.value).startswith(f"{p}: expected valid TOML, but got: ")


def test_missing_file(tmp_path):
    p = tmp_path / "nope.toml"
    with pytest.raises(ConfigError) as err:
        load_config(p)
    assert str(err.value) == f"{p}: expected a readable TOML file, but it does not exist"


def test_integer_accepted_for_float_fields():
    cfg = config_from_dict({"vehicle": {"mass_kg": 1500}})
    assert cfg.vehicle.mass_kg == 1500.0 and isinstance(cfg.vehicle.mass_kg, float)


def test_cli_exits_2_with_one_line_and_no_traceback(tmp_path):
    p = _write(tmp_path, "[vehicle]\nmass_kg = -3\n")
    r = subprocess.run([sys.executable, "-m", "bevhil", "simulate", "--config", str(p),
                        "--out", str(tmp_path / "t.csv")], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2
    assert r.stderr == f"error: {p}: vehicle.mass_kg: expected a number > 0, but got -3\n"
    assert "Traceback" not in r.stdout + r.stderr
