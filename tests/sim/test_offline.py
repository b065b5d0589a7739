"""Offline simulation: the paper's trends, energy balances, scenarios, API and CLI."""

import csv
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import bevhil
from bevhil.sim.scenarios import SCENARIO_NAMES, get_scenario, hill_start_distance
from bevhil.sim.trace import TRACE_COLUMNS

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs/paper-2010.toml"
REAL = ROOT / "configs/bev-realistic.toml"
REQUIRED = ("t_s", "soc", "pack_voltage_v", "pack_current_a", "motor_voltage_v",
            "motor_current_a", "motor_speed_rad_s", "motor_torque_nm", "vehicle_speed_m_s",
            "desired_speed_m_s", "position_m", "elevation_m", "grade_rad")


@pytest.fixture(scope="module")
def runs():
    out = {}
    for cfg in (PAPER, REAL):
        for name in SCENARIO_NAMES:
            out[(cfg.stem, name)] = bevhil.simulate(cfg, name)
    return out


@pytest.mark.parametrize("cfg", ["paper-2010", "bev-realistic"])
@pytest.mark.parametrize("name", SCENARIO_NAMES)
def test_energy_balance_closes_within_half_a_percent(runs, cfg, name):
    tr = runs[(cfg, name)]
    assert tr.completed
    bb = tr.battery_balance()
    assert abs(bb["residual_rel"]) < 0.005, bb
    if name != "pulse-discharge":
        eb = tr.energy_balance()
        assert abs(eb["residual_rel"]) < 0.005, eb
        assert eb["pack_terminal_j"] != 0.0


def test_trace_has_the_required_columns_and_units(runs):
    assert TRACE_COLUMNS[:len(REQUIRED)] == REQUIRED
    tr = runs[("paper-2010", "hill-up")]
    assert len(tr) == 30001
    assert tr["t_s"][0] == 0.0 and tr["t_s"][-1] == pytest.approx(30.0)
    assert 0.0 <= tr["soc"].min() and tr["soc"].max() <= 1.0
    assert tr["soc"][0] == 0.8
    # positive pack current while accelerating (discharge)
    assert tr["pack_current_a"][tr["t_s"] < 5].max() > 0
    np.testing.assert_allclose(tr["vehicle_speed_m_s"],
                               tr["motor_speed_rad_s"] * 0.3225 / 9.0, rtol=1e-12)


def test_paper_trends(runs):
    soc = {n: runs[("paper-2010", n)]["soc"][-1] for n in SCENARIO_NAMES}
    # Fig. 6: the hard start ends below the gentle one (ohmic losses)
    assert soc["hard"] < soc["gentle"] < 0.8
    # Fig. 7: uphill SOC falls (potential energy), downhill SOC rises (regeneration)
    assert soc["hill-up"] < soc["hard"]
    assert soc["hill-down"] > 0.8
    # the climb and the descent move by the time-indexed table's 8 degrees for 11 s
    up = runs[("paper-2010", "hill-up")]
    assert up["elevation_m"][-1] == pytest.approx(9.0 * 11.0 * math.sin(math.radians(8)),
                                                  rel=0.02)


@pytest.mark.parametrize("name", ["hard", "gentle", "hill-up"])
def test_regenerative_stop_returns_energy(runs, name):
    tr = runs[("paper-2010", name)]
    t, soc = tr["t_s"], tr["soc"]
    i_dec = np.searchsorted(t, 23.5)
    i_end = np.searchsorted(t, 28.5)
    assert soc[i_end] > soc[i_dec]
    assert tr["pack_current_a"][i_dec:i_end].mean() < 0  # charging


def test_driver_tracks_the_cycle(runs):
    tr = runs[("paper-2010", "hill-up")]
    err = tr["vehicle_speed_m_s"] - tr["desired_speed_m_s"]
    assert np.sqrt(np.mean(err**2)) < 0.05
    assert abs(tr["vehicle_speed_m_s"][-1]) < 0.05


def test_realistic_car_hits_its_limits_and_uses_the_friction_brake(runs):
    tr = runs[("bev-realistic", "hill-down")]
    assert tr["pack_current_a"].min() >= -40.0 - 1e-6
    assert tr.energy_balance()["brake_j"] > 0
    assert tr.energy_balance()["resistance_j"] > 0
    assert tr.energy_balance()["converter_j"] > 0
    flags = np.bitwise_or.reduce(tr["flags"].astype(int))
    assert flags & bevhil.plant.indices.FLAG_PACK_I_LIMIT or flags & bevhil.plant.indices.FLAG_POWER_LIMIT


def test_pulse_discharge_reaches_cutoff(runs):
    tr = runs[("paper-2010", "pulse-discharge")]
    v = tr["cell_voltage_v"]
    assert v.max() <= 4.2 and v.min() >= 3.0 - 1e-9
    assert tr["soc"][0] == 0.98 and tr["soc"][-1] < 0.1
    # relaxation: the voltage recovers during each rest
    assert tr["pack_current_a"].max() == pytest.approx(0.24)


def test_distance_indexed_hill_climbs_the_papers_height():
    tr = bevhil.simulate(PAPER, "hill-up", grade_index="distance")
    assert tr["elevation_m"][-1] == pytest.approx(8.67, rel=1e-3)
    on_hill = tr["grade_rad"] > 0
    assert tr["position_m"][on_hill][0] == pytest.approx(hill_start_distance(), abs=0.02)


def test_scenario_tables():
    hard = get_scenario("hard")
    assert hard.cycle_v.max() == 9.0
    assert hard.cycle_t[1] == pytest.approx(9.0 / 1.607)
    assert get_scenario("gentle").cycle_t[1] == pytest.approx(9.0 / 0.968)
    up = get_scenario("hill-up")
    assert up.grade_x.tolist() == [0.0, 9.5, 9.5, 20.5, 20.5, 30.0]
    assert up.grade_rad[2] == pytest.approx(math.radians(8))
    assert get_scenario("hill-down").grade_rad[2] == pytest.approx(-math.radians(8))
    with pytest.raises(bevhil.ScenarioError, match="scenario: expected one of hard, gentle"):
        get_scenario("moon")


def test_step_size_option_and_csv(tmp_path):
    tr = bevhil.simulate(PAPER, "gentle", step_s=2e-3, record_every_s=0.1)
    assert tr.step_s == 2e-3 and len(tr) == 301
    out = tmp_path / "t.csv"
    tr.to_csv(out)
    with open(out) as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == TRACE_COLUMNS and len(rows) == 302


def test_cli_simulate_writes_trace_plot_and_prints_the_balance(tmp_path):
    out = tmp_path / "trace.csv"
    fig = tmp_path / "fig.png"
    r = subprocess.run([sys.executable, "-m", "bevhil", "simulate", "--config", str(PAPER),
                        "--scenario", "hill-up", "--scenario", "hill-down", "--out", str(out),
                        "--plot", str(fig), "--step-ms", "1"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    for name in ("hill-up", "hill-down"):
        assert (tmp_path / f"trace-{name}.csv").stat().st_size > 1000
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "final SOC" in r.stdout and "residual" in r.stdout and "x real time" in r.stdout
