"""DC PM motor (model.md eqs. 1-2) and the vehicle (eq. 3) in steady state."""

import math

import numpy as np
import pytest

from bevhil.config import Config, with_overrides
from bevhil.plant import indices as ix
from bevhil.plant.motor import motor_constant
from bevhil.sim.plant import Plant


def test_motor_constant_from_ratings():
    # k = (V_nom - R_a I_nom) / omega_nom = (150 - 0.0175 * 96) / (2 pi 3600/60)
    k = motor_constant(150.0, 0.0175, 96.0, 3600.0)
    assert k == pytest.approx(148.32 / (2 * math.pi * 60), rel=1e-12)
    assert k == pytest.approx(0.39343, abs=1e-5)


def _plant(**over):
    cfg = with_overrides(Config(), **over) if over else Config()
    pl = Plant(cfg, 1e-3)
    return pl


def test_no_load_speed_is_voltage_over_k_and_torque_is_k_i():
    """At no load (I = 0) the terminal voltage is k*omega, i.e. no-load speed = V/k; the
    electromagnetic torque is k*I."""
    pl = _plant()
    k = pl.p[ix.P_K]
    pl.x[ix.X_OMEGA] = 300.0
    pl.x[ix.X_IM] = 0.0
    pl.command(ix.MODE_OFF)
    pl.refresh()
    v = pl.y[ix.Y_MOTOR_V]
    assert v == pytest.approx(k * 300.0, rel=1e-12)
    assert v / k == pytest.approx(300.0)  # no-load speed for this voltage
    pl.x[ix.X_IM] = 80.0
    pl.command(ix.MODE_TORQUE, 80.0 * k)  # I_ref = I: no L dI/dt
    pl.refresh()
    assert pl.y[ix.Y_TORQUE] == pytest.approx(k * 80.0, rel=1e-12)
    assert pl.y[ix.Y_MOTOR_V] == pytest.approx(0.0175 * 80.0 + k * 300.0, rel=1e-12)


def test_speed_mode_reaches_no_load_steady_state():
    """Speed loop on a flat, frictionless road: omega -> omega_ref, I -> 0, V -> k omega."""
    pl = _plant()
    k = pl.p[ix.P_K]
    pl.command(ix.MODE_SPEED, speed_rad_s=200.0)
    for _ in range(30000):
        pl.step()
    assert pl.y[ix.Y_OMEGA] == pytest.approx(200.0, rel=1e-3)
    assert abs(pl.y[ix.Y_MOTOR_I]) < 0.5
    assert pl.y[ix.Y_MOTOR_V] == pytest.approx(k * pl.y[ix.Y_OMEGA], abs=0.02)


def test_speed_mode_on_a_grade_holds_with_torque_balancing_gravity():
    """Steady state on a constant grade: k*I = m g sin(a) R / G (eq. 1 and 3)."""
    pl = _plant()
    a = 0.05
    pl.set_grade_override(a)
    pl.command(ix.MODE_SPEED, speed_rad_s=150.0)
    for _ in range(40000):
        pl.step()
    m, g, r, gear = 1613.0, 9.8, 0.3225, 9.0
    assert pl.y[ix.Y_OMEGA] == pytest.approx(150.0, rel=1e-3)
    assert pl.y[ix.Y_TORQUE] == pytest.approx(m * g * math.sin(a) * r / gear, rel=1e-3)


def test_constant_torque_accelerates_at_tau_g_over_r_meq():
    pl = _plant()
    tau = 40.0
    pl.command(ix.MODE_TORQUE, tau)
    for _ in range(100):  # let the 1 ms current loop settle
        pl.step()
    v0, t0 = pl.y[ix.Y_SPEED], pl.t
    for _ in range(1000):
        pl.step()
    acc = (pl.y[ix.Y_SPEED] - v0) / (pl.t - t0)
    m_eq = 1613.0 + 0.0236 * 9.0**2 / 0.3225**2  # about 18 kg of reflected inertia
    assert m_eq - 1613.0 == pytest.approx(18.38, abs=0.01)
    assert acc == pytest.approx(tau * 9.0 / (0.3225 * m_eq), rel=1e-4)


def test_motor_limits_clip_current_and_flag():
    pl = _plant(limits={"enabled": True})
    pl.command(ix.MODE_TORQUE, 500.0)
    for _ in range(50):
        pl.step()
    assert pl.y[ix.Y_I_REF] == pytest.approx(192.0)
    assert pl.flags & ix.FLAG_MOTOR_LIMIT


def test_friction_brake_takes_what_regeneration_cannot():
    cfg = with_overrides(Config(), limits={"enabled": True},
                         vehicle={"friction_brake": True, "max_brake_force_n": 10000.0},
                         battery={"max_charge_current_a": 5.0})
    pl = Plant(cfg, 1e-3)
    pl.x[ix.X_OMEGA] = 250.0
    pl.u[ix.U_BRAKE_BLEND] = 1.0
    pl.command(ix.MODE_TORQUE, -70.0)
    for _ in range(200):
        pl.step()
    assert pl.y[ix.Y_PACK_I] >= -5.0 - 1e-9  # charge limit holds
    assert pl.y[ix.Y_BRAKE_F] > 0.0
    k = pl.p[ix.P_K]
    total_nm = k * pl.y[ix.Y_I_REF] - pl.y[ix.Y_BRAKE_F] * 0.3225 / 9.0
    assert total_nm == pytest.approx(-70.0, rel=1e-9)


def test_infinite_torque_request_is_limited_not_propagated():
    pl = _plant()
    pl.command(ix.MODE_TORQUE, math.inf)
    assert pl.step()
    assert np.all(np.isfinite(pl.x)) and np.all(np.isfinite(pl.y[:ix.Y_ICHG_LIM]))
    assert pl.flags & ix.FLAG_POWER_LIMIT


def test_nonfinite_state_is_rolled_back_and_flagged():
    pl = _plant()
    pl.command(ix.MODE_TORQUE, math.nan)
    before = pl.x.copy()
    ok = pl.step()
    assert not ok
    np.testing.assert_array_equal(pl.x, before)
    assert pl.flags & ix.FLAG_NONFINITE
    assert pl.nonfinite_steps == 1
