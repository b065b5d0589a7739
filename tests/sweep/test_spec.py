"""Spec validation: the one-line error format, asserted exactly; grid and random sampling."""

from __future__ import annotations

import pytest

from bevhil.cli import main
from bevhil.errors import ConfigError
from bevhil.sweep.spec import load_spec, spec_from_dict

S = "s.toml"


def err(data):
    with pytest.raises(ConfigError) as e:
        spec_from_dict(data, S, root="configs")
    return str(e.value)


def test_example_spec_loads():
    spec = load_spec("configs/sweep-example.toml")
    assert spec.size == 5 * 3 * 2 * 3
    assert spec.base.source.endswith("bev-realistic.toml")
    pts = spec.points()
    assert len(pts) == spec.size and pts[0] == {
        "vehicle.gear_ratio": 7.0, "battery.cells_parallel": 8, "motor.peak_current_a": 192.0,
        "vehicle.mass_kg": 1500.0}
    assert spec.options().soc_window == (0.1, 0.9)
    cfg = spec.configs(pts[-1:], start=89)[0]
    assert cfg.vehicle.gear_ratio == 11.0 and cfg.battery.cells_parallel == 16
    assert cfg.source == "configs/sweep-example.toml: configuration 89"


@pytest.mark.parametrize("data,msg", [
    ({"sweeep": {}},
     "s.toml: sweeep: expected one of the known sections (sweep, metrics, parameters), but got "
     "an unknown section"),
    ({"sweep": {"sample": "sobol"}},
     's.toml: sweep.sample: expected one of "grid", "random", but got "sobol"'),
    ({"sweep": {"seeds": 1}},
     "s.toml: sweep.seeds: expected one of the known keys (base, chunk_size, count, "
     "max_configurations, sample, seed), but got an unknown key"),
    ({"metrics": {"cycle": "nedc"}},
     's.toml: metrics.cycle: expected one of "hard", "gentle", "hill-up", "hill-down", '
     '"udds", "hwfet", "wltc3b", but got "nedc"'),
    ({"metrics": {"step_s": 0}},
     "s.toml: metrics.step_s: expected a number >= 0.0001 and <= 0.1, but got 0"),
    ({"metrics": {"soc_window_lo": 0.8, "soc_window_hi": 0.2}},
     "s.toml: metrics.soc_window_hi: expected a number > metrics.soc_window_lo (0.8), "
     "but got 0.2"),
    ({"parameters": {"vehicle.gear": [9.0]}},
     "s.toml: parameters.vehicle.gear: expected one of the known keys of [vehicle] "
     "(air_density_kg_m3, drag_area_m2, friction_brake, gear_ratio, gravity_m_s2, "
     "mass_kg, max_brake_force_n, rolling_resistance, sign_smoothing_speed_m_s, "
     "tire_radius_m), but got an unknown key"),
    ({"parameters": {"bus.bitrate": [1]}},
     's.toml: parameters.bus.bitrate: expected a key "section.key" with section one of '
     'battery, converter, motor, vehicle, driver, limits, but got "bus.bitrate"'),
    ({"parameters": {"vehicle.gear_ratio": [9.0, -1.0]}},
     "s.toml: parameters.vehicle.gear_ratio[1]: expected a number > 0, but got -1.0"),
    ({"parameters": {"battery.cells_series": [74, 80.5]}},
     "s.toml: parameters.battery.cells_series[1]: expected an integer >= 1 and <= 1000, "
     "but got 80.5"),
    ({"parameters": {"vehicle.mass_kg": 1500.0}},
     "s.toml: parameters.vehicle.mass_kg: expected a list of values or a table "
     "{min, max, steps}, but got 1500.0"),
    ({"parameters": {"vehicle.mass_kg": {"min": 1500.0, "max": 1600.0}}},
     "s.toml: parameters.vehicle.mass_kg: expected a table with max, min, steps, but got no "
     "steps"),
    ({"parameters": {"vehicle.mass_kg": {"min": 1500.0, "max": 1400.0, "steps": 2}}},
     "s.toml: parameters.vehicle.mass_kg.max: expected a number >= min (1500.0), but got "
     "1400.0"),
    ({"sweep": {"sample": "random"},
      "parameters": {"vehicle.mass_kg": {"min": 1.0, "max": 2.0, "steps": 3}}},
     "s.toml: parameters.vehicle.mass_kg.steps: expected one of the known keys (max, min), "
     "but got an unknown key"),
    ({"sweep": {"max_configurations": 10},
      "parameters": {"vehicle.mass_kg": {"min": 1.0, "max": 2.0, "steps": 4},
                     "vehicle.gear_ratio": [7.0, 8.0, 9.0]}},
     "s.toml: sweep.max_configurations: expected a grid of at most 10 configurations, "
     "but got 12"),
])
def test_errors(data, msg):
    assert err(data) == msg


def test_cross_field_error_names_the_configuration():
    spec = spec_from_dict({"parameters": {"motor.peak_current_a": [192.0, 50.0]}}, S)
    with pytest.raises(ConfigError) as e:
        spec.configs()
    assert str(e.value) == ("s.toml: configuration 1: motor.peak_current_a: expected a number "
                            ">= motor.rated_current_a (96.0), but got 50.0")


def test_random_sample_is_seeded():
    data = {"sweep": {"sample": "random", "count": 20, "seed": 7},
            "parameters": {"vehicle.mass_kg": {"min": 1400.0, "max": 1800.0},
                           "battery.cells_parallel": {"min": 6, "max": 10},
                           "vehicle.gear_ratio": [7.0, 9.0]}}
    a = spec_from_dict(data, S).points()
    assert a == spec_from_dict(data, S).points()
    assert a != spec_from_dict({**data, "sweep": {**data["sweep"], "seed": 8}}, S).points()
    assert all(1400 <= p["vehicle.mass_kg"] <= 1800 for p in a)
    assert {p["battery.cells_parallel"] for p in a} <= set(range(6, 11))
    assert all(isinstance(p["battery.cells_parallel"], int) for p in a)
    assert {p["vehicle.gear_ratio"] for p in a} <= {7.0, 9.0}


def test_integer_range_grid_rounds_and_dedups():
    spec = spec_from_dict({"parameters": {"battery.cells_parallel":
                                          {"min": 8, "max": 10, "steps": 5}}}, S)
    assert spec.parameters[0].values == (8, 9, 10)


def test_cli_error_exit_2(tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_text('[parameters]\n"vehicle.gear_ratio" = [0.0]\n')
    assert main(["sweep", str(p), "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err == (
        f"error: {p}: parameters.vehicle.gear_ratio[0]: expected a number > 0, but got 0.0\n")
    assert main(["sweep", str(tmp_path / "missing.toml")]) == 2
    assert capsys.readouterr().err == (
        f"error: {tmp_path / 'missing.toml'}: expected a readable TOML file, but it does not exist\n")


def test_metrics_kernel_reaches_the_options():
    data = {"parameters": {"vehicle.mass_kg": [1500.0]}}
    assert spec_from_dict(data, S).options().kernel == "lanes"
    spec = spec_from_dict({**data, "metrics": {"kernel": "lanes-exact"}}, S)
    assert spec.options().kernel == "lanes-exact"
    assert "metrics.kernel" in err({**data, "metrics": {"kernel": "simd"}})
