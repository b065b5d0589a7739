"""Metrics against hand calculations (model.md formulas, written out independently here)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.optimize import brentq

from bevhil.config import load_config, with_overrides
from bevhil.plant.battery import cell_rs, cell_voc
from bevhil.plant.motor import motor_constant
from bevhil.sweep.metrics import MetricOptions, evaluate, full_torque, metrics_for, voc_integral

PAPER = "configs/paper-2010.toml"
REAL = "configs/bev-realistic.toml"


def _max_tractive_force(cfg, v):
    """Largest force at the wheels at speed v (m/s), pack at rest at the initial SOC, every
    limit of bev-realistic as documented in plant/model.py (prepare, steps 1-3)."""
    b, c, m, veh = cfg.battery, cfg.converter, cfg.motor, cfg.vehicle
    s = b.initial_soc
    e = b.cells_series * cell_voc(s)  # RC circuits relaxed
    r = b.cells_series / b.cells_parallel * cell_rs(s)
    i_hi = min(e / (2 * r), (e - b.cells_series * b.cell_voltage_min_v) / r,
               b.max_discharge_current_a, c.max_current_a)
    p_hi = min((e - r * i_hi) * i_hi, c.max_power_w)
    k = motor_constant(m.rated_voltage_v, m.resistance_ohm, m.rated_current_a, m.rated_speed_rpm)
    w = v * veh.gear_ratio / veh.tire_radius_m
    # (R_a + c) I^2 + (k w + b) I + a = p_hi, positive root
    A, B, C = m.resistance_ohm + c.loss_quadratic_w_per_a2, k * w + c.loss_linear_w_per_a, \
        c.loss_constant_w - p_hi
    i_pow = (-B + math.sqrt(B * B - 4 * A * C)) / (2 * A)
    i = min(m.peak_current_a, m.peak_power_w / (k * w) if w > 0 else math.inf, i_pow)
    return k * i * veh.gear_ratio / veh.tire_radius_m


def _resistance(cfg, v):
    veh = cfg.vehicle
    return (veh.rolling_resistance * veh.mass_kg * veh.gravity_m_s2
            * math.tanh(v / veh.sign_smoothing_speed_m_s)
            + 0.5 * veh.air_density_kg_m3 * veh.drag_area_m2 * v * v)


@pytest.mark.parametrize("plant", ["quasi-static", "full"])
def test_top_speed_is_where_tractive_force_equals_resistance(plant):
    cfg = load_config(REAL)
    v_star = brentq(lambda v: _max_tractive_force(cfg, v) - _resistance(cfg, v), 1.0, 100.0,
                    xtol=1e-12)
    m = metrics_for(cfg, MetricOptions(plant=plant))
    assert m["top_speed_kmh"] == pytest.approx(v_star * 3.6, rel=1e-7)
    assert 100 < m["top_speed_kmh"] < 160  # ~129 km/h: power-limited, drag-dominated


def test_gradeability_hand_calculation():
    cfg = load_config(REAL)
    v = 50 / 3.6
    veh = cfg.vehicle
    f_avail = _max_tractive_force(cfg, v) - 0.5 * veh.air_density_kg_m3 * veh.drag_area_m2 * v * v
    mg = veh.mass_kg * veh.gravity_m_s2
    crr = veh.rolling_resistance * math.tanh(v / veh.sign_smoothing_speed_m_s)
    alpha = brentq(lambda a: mg * (math.sin(a) + crr * math.cos(a)) - f_avail, 0.0, 1.0,
                   xtol=1e-14)
    m = metrics_for(cfg, MetricOptions(grade_speed_kmh=50.0))
    assert m["gradeability_pct"] == pytest.approx(100 * math.tan(alpha), rel=1e-8)
    # above the top speed the speed cannot be held even on the flat
    assert math.isnan(metrics_for(cfg, MetricOptions(grade_speed_kmh=200.0))["gradeability_pct"])


def test_paper_car_has_no_top_speed():
    """No drag, no rolling resistance, no motor speed limit: force > resistance = 0."""
    cfg = load_config(PAPER)
    assert math.isinf(metrics_for(cfg)["top_speed_kmh"])
    capped = metrics_for(cfg, MetricOptions(max_motor_speed_rpm=7200.0))
    assert capped["top_speed_kmh"] == pytest.approx(
        7200 * 2 * math.pi / 60 * 0.3225 / 9 * 3.6, rel=1e-12)


def _constant_force_car():
    """Paper car (no resistance) with limits on and only the motor's peak current binding:
    huge pack, converter and motor power ratings, so k * I_peak holds up to 100 km/h."""
    cfg = load_config(PAPER)
    return with_overrides(
        cfg, limits={"enabled": True},
        battery={"cells_parallel": 40, "cell_voltage_min_v": 2.0,
                 "max_discharge_current_a": math.inf},
        converter={"max_current_a": math.inf, "max_power_w": math.inf},
        motor={"peak_power_w": 1e7})


@pytest.mark.parametrize("plant", ["quasi-static", "full"])
def test_time_to_speed_at_constant_force(plant):
    cfg = _constant_force_car()
    m, veh = cfg.motor, cfg.vehicle
    k = motor_constant(m.rated_voltage_v, m.resistance_ohm, m.rated_current_a, m.rated_speed_rpm)
    force = k * m.peak_current_a * veh.gear_ratio / veh.tire_radius_m
    m_eq = veh.mass_kg + m.inertia_kg_m2 * (veh.gear_ratio / veh.tire_radius_m) ** 2
    assert full_torque(cfg) == pytest.approx(k * m.peak_current_a, rel=1e-15)
    res = metrics_for(cfg, MetricOptions(plant=plant))
    for kmh, col in ((50, "t_0_50_s"), (100, "t_0_100_s")):
        t_an = m_eq * (kmh / 3.6) / force  # v = F t / m_eq
        if plant == "quasi-static":  # the force is exactly constant from t = 0
            assert res[col] == pytest.approx(t_an, rel=1e-10)
        else:  # the closed current loop lags by tau_c: first-order step response
            assert res[col] == pytest.approx(t_an + m.current_loop_time_constant_s, abs=2e-5)


def test_limits_off_full_torque_is_the_driver_bound():
    cfg = load_config(PAPER)
    assert full_torque(cfg) == cfg.driver.max_torque_nm == 150.0
    assert full_torque(cfg, 99.0) == 99.0


def test_voc_integral_and_range_identity():
    assert voc_integral(0.1, 0.9) == pytest.approx(quad(cell_voc, 0.1, 0.9, epsabs=1e-13)[0],
                                                   rel=1e-12)
    cfg = load_config(REAL)
    m = metrics_for(cfg, MetricOptions(soc_window=(0.2, 0.8)))
    b = cfg.battery
    usable_wh = b.cells_series * b.cells_parallel * b.cell_capacity_ah * voc_integral(0.2, 0.8)
    assert m["usable_energy_kwh"] == pytest.approx(usable_wh / 1000, rel=1e-12)
    assert m["range_km"] == pytest.approx(usable_wh / m["chem_wh_per_km"], rel=1e-12)
    assert (m["soc_window_lo"], m["soc_window_hi"]) == (0.2, 0.8)
    assert 0 < m["soc_used"] < 0.05 and m["cycle_completed"]
    # distance of the hard cycle: the table integral (the driver tracks it closely)
    assert m["cycle_distance_km"] == pytest.approx(0.200, abs=0.002)


# Stated tolerance of the quasi-static plant against the full model (docs/sweep.md).
QS_TOL = {"t_0_50_s": 1e-3, "t_0_100_s": 1e-3, "top_speed_kmh": 1e-9,
          "gradeability_pct": 1e-9, "energy_wh_per_km": 3e-3, "range_km": 3e-3,
          "soc_used": 3e-3}


@pytest.mark.parametrize("path,cycle", [(PAPER, "hard"), (PAPER, "hill-up"), (REAL, "gentle"),
                                        (REAL, "hill-down")])
def test_quasi_static_agrees_with_full_model(path, cycle):
    base = load_config(path)
    cfgs = [with_overrides(base, vehicle={"mass_kg": m, "gear_ratio": g})
            for m, g in ((1400.0, 7.0), (1613.0, 9.0), (1900.0, 11.0))]
    qs = evaluate(cfgs, MetricOptions(cycle=cycle, plant="quasi-static"))
    full = evaluate(cfgs, MetricOptions(cycle=cycle, plant="full"))
    for col, tol in QS_TOL.items():
        a, b = qs[col], full[col]
        both = np.isfinite(a) & np.isfinite(b)
        assert np.array_equal(np.isfinite(a), np.isfinite(b)), col
        np.testing.assert_allclose(a[both], b[both], rtol=tol, err_msg=col)
