"""bevhil's plant against an independent scipy ``solve_ivp`` solution of the same equations.

The reference below is written from ../shared/model.md, not from bevhil's kernels: plain
Python floats and the math module. From bevhil it takes only the scenario tables, the config
values and the driver gains, and it runs ``bevhil.simulate`` to compare with.

Equations (model.md; bevhil's documented modelling choices in brackets):
- pack of N_s x N_p Chen cells: V_oc x N_s, resistors x N_s/N_p, capacitors x N_p/N_s,
  dSOC/dt = -(I_p/N_p)/(3600 Ah), dV_ts/dt = I_p/C_ts - V_ts/(R_ts C_ts) (same for tl),
  V_t = V_oc - R_s I_p - V_ts - V_tl;
- converter [ideal in the paper config]: V_t I_p = V_m I_m, I_p the root nearest zero of
  (E - R_s I) I = P with E = V_oc - V_ts - V_tl;
- motor eq. 2 gives V_m = R_a I + L_a I' + k w, [I' = (I_ref - I)/tau_c, I_ref = T/k];
- eq. 1 + eq. 3: (J_a + m (R/rho)^2) w' = k I - m g sin(alpha) R/rho;
- driver [discrete PID every driver.period_s, output held]: P + I with back-calculation
  anti-windup, derivative on the measurement, clamp at +-max_torque;
- terrain [time-indexed]: 8 degrees from 9.5 s to 20.5 s.

Integration: segment by segment over each driver period with the torque request and the
grade held (9.5 s and 20.5 s fall on segment boundaries), DOP853 at rtol = atol = 1e-10.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper-2010.toml"

# ---- model.md cell functions (SOC 0..1; V, ohm, F) -----------------------------------------


def cell_functions(s: float) -> tuple[float, float, float, float, float, float]:
    """(V_oc, R_s, R_ts, C_ts, R_tl, C_tl) of the Chen & Rincon-Mora cell at SOC ``s``."""
    exp = math.exp
    voc = -1.031 * exp(-35.0 * s) + 3.685 + 0.2156 * s - 0.1178 * s * s + 0.3201 * s * s * s
    rs = 0.1562 * exp(-24.37 * s) + 0.07446
    rts = 0.3208 * exp(-29.14 * s) + 0.04669
    cts = -752.9 * exp(-13.51 * s) + 703.6
    rtl = 6.603 * exp(-155.2 * s) + 0.04984
    ctl = -6056.0 * exp(-27.12 * s) + 4475.0
    return voc, rs, rts, cts, rtl, ctl


class Reference:
    """The powertrain of model.md with bevhil's documented choices, as plain floats.

    State y = (SOC, V_ts, V_tl, I_m, omega, position, elevation), pack quantities in V, A.
    """

    def __init__(self, cfg):
        b, m, v = cfg.battery, cfg.motor, cfg.vehicle
        assert cfg.converter.loss_constant_w == 0.0 and cfg.converter.loss_linear_w_per_a == 0.0
        assert cfg.converter.loss_quadratic_w_per_a2 == 0.0, "reference: ideal converter only"
        assert v.rolling_resistance == 0.0 and v.drag_area_m2 == 0.0, "reference: paper car only"
        assert not cfg.limits.enabled, "reference: no limits"
        self.ns = float(b.cells_series)
        self.np_ = float(b.cells_parallel)
        self.cap_as = 3600.0 * b.cell_capacity_ah
        self.ra = m.resistance_ohm
        self.la = m.inductance_h
        omega_nom = 2.0 * math.pi * m.rated_speed_rpm / 60.0
        self.k = (m.rated_voltage_v - m.resistance_ohm * m.rated_current_a) / omega_nom
        self.tau = m.current_loop_time_constant_s
        self.mass = v.mass_kg
        self.r_g = v.tire_radius_m / v.gear_ratio
        self.g = v.gravity_m_s2
        self.j_eq = m.inertia_kg_m2 + v.mass_kg * self.r_g * self.r_g
        # held over a segment
        self.i_ref = 0.0
        self.sin_a = 0.0

    def algebraic(self, y):
        """(pack current, pack terminal voltage, motor voltage, dI_m/dt) at state ``y``."""
        soc, vts, vtl, im, w = y[0], y[1], y[2], y[3], y[4]
        s = min(max(soc, 0.0), 1.0)
        voc, rs, _, _, _, _ = cell_functions(s)
        e = self.ns * voc - vts - vtl
        r = self.ns / self.np_ * rs
        di = (self.i_ref - im) / self.tau
        vm = self.ra * im + self.la * di + self.k * w
        pw = vm * im
        ip = 2.0 * pw / (e + math.sqrt(e * e - 4.0 * r * pw))
        return ip, e - r * ip, vm, di

    def rhs(self, t, y):
        soc, vts, vtl, im, w = y[0], y[1], y[2], y[3], y[4]
        s = min(max(soc, 0.0), 1.0)
        voc, rs, rts, cts, rtl, ctl = cell_functions(s)
        ns, npar = self.ns, self.np_
        sr = ns / npar
        e = ns * voc - vts - vtl
        r = sr * rs
        di = (self.i_ref - im) / self.tau
        pw = (self.ra * im + self.la * di + self.k * w) * im
        disc = e * e - 4.0 * r * pw
        # beyond the pack's maximum power only on the solver's rejected trial steps
        ip = 2.0 * pw / (e + math.sqrt(disc)) if disc >= 0.0 else e / (2.0 * r)
        cts_p = cts / sr
        ctl_p = ctl / sr
        dw = (self.k * im - self.mass * self.g * self.sin_a * self.r_g) / self.j_eq
        v = w * self.r_g
        return [
            -ip / (npar * self.cap_as),
            ip / cts_p - vts / (sr * rts * cts_p),
            ip / ctl_p - vtl / (sr * rtl * ctl_p),
            di,
            dw,
            v,
            v * self.sin_a,
        ]


class PID:
    """bevhil's driver as its docs describe it (sim/driver.py), reimplemented."""

    def __init__(self, d, dt):
        self.kp, self.ki, self.kd = d.kp_nm_per_m_s, d.ki_nm_per_m, d.kd_nm_s2_per_m
        self.tmax, self.kaw, self.dt = d.max_torque_nm, d.anti_windup_gain_per_s, dt
        self.integral = 0.0
        self.prev = None

    def __call__(self, v_des, v):
        e = v_des - v
        deriv = 0.0 if self.prev is None else -(v - self.prev) / self.dt
        self.prev = v
        u_unsat = self.kp * e + self.integral + self.kd * deriv
        u = min(max(u_unsat, -self.tmax), self.tmax)
        self.integral += self.dt * (self.ki * e + self.kaw * (u - u_unsat))
        return u


def reference_run(cfg, scenario, *, method="DOP853", rtol=1e-10, atol=1e-10, rhs=None,
                  set_sample=None):
    """Integrate the scenario segment by segment over each driver period.

    Returns a dict of arrays at every driver sample t_k (outputs with the new torque request,
    as bevhil records them) and the final state. ``rhs``/``set_sample`` substitute another
    right-hand side (the benchmark passes bevhil's compiled one) with the same state layout.
    """
    ref = Reference(cfg)
    dt = cfg.driver.period_s
    n = int(round(scenario.duration_s / dt))
    pid = PID(cfg.driver, dt)
    y = [cfg.battery.initial_soc, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    out = {key: np.empty(n + 1) for key in
           ("t_s", "soc", "pack_voltage_v", "pack_current_a", "motor_current_a",
            "motor_speed_rad_s", "motor_voltage_v", "position_m", "elevation_m",
            "torque_request_nm")}
    fun = rhs or ref.rhs
    nfev = 0
    for j in range(n + 1):
        t0 = j * dt
        if j < n:
            v_des = float(np.interp(t0, scenario.cycle_t, scenario.cycle_v))
            torque = pid(v_des, y[4] * ref.r_g)
            ref.i_ref = torque / ref.k
            # grade held over the segment: the table at its midpoint (breakpoints on edges)
            alpha = float(np.interp(t0 + 0.5 * dt, scenario.grade_x, scenario.grade_rad))
            ref.sin_a = math.sin(alpha)
        ip, vt, vm, _ = ref.algebraic(y)
        for key, val in (("t_s", t0), ("soc", y[0]), ("pack_voltage_v", vt),
                         ("pack_current_a", ip), ("motor_current_a", y[3]),
                         ("motor_speed_rad_s", y[4]), ("motor_voltage_v", vm),
                         ("position_m", y[5]), ("elevation_m", y[6]),
                         ("torque_request_nm", torque)):
            out[key][j] = val
        if j == n:
            break
        if set_sample is not None:
            set_sample(t0, ref.i_ref, alpha)
        sol = solve_ivp(fun, (t0, t0 + dt), y, method=method, rtol=rtol, atol=atol)
        assert sol.success, sol.message
        nfev += sol.nfev
        y = sol.y[:, -1].tolist()
    out["nfev"] = nfev
    return out


# ---- the comparison -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def hill_up_runs():
    import bevhil
    from bevhil.config import load_config
    from bevhil.sim.scenarios import get_scenario

    cfg = load_config(PAPER)
    sc = get_scenario("hill-up", "time")
    assert cfg.terrain.grade_index == "time"
    t0 = time.perf_counter()
    ref = reference_run(cfg, sc)
    ref_wall = time.perf_counter() - t0
    tr = bevhil.simulate(PAPER, "hill-up", step_s=1e-3)
    assert tr.completed
    every = int(round(cfg.driver.period_s / 1e-3))
    rows = np.arange(0, len(tr), every)
    assert len(rows) == len(ref["t_s"])
    np.testing.assert_allclose(tr["t_s"][rows], ref["t_s"], atol=1e-9)
    return cfg, ref, tr, rows, ref_wall


def _errors(ref, tr, rows, mask=None):
    keys = ("soc", "pack_voltage_v", "motor_speed_rad_s", "motor_current_a", "pack_current_a")
    m = slice(None) if mask is None else mask
    errs = {}
    for key in keys:
        d = np.abs(tr[key][rows][m] - ref[key][m])
        i = int(np.argmax(d))
        errs[key] = (float(d[i]), float(ref["t_s"][m][i]))
    return errs


def _fmt(errs):
    return ", ".join(f"{k} {v:.3g} at t={t:.2f}s" for k, (v, t) in errs.items())


def test_reference_is_the_paper_run(hill_up_runs):
    """Sanity: the reference climbs the hill and ends near standstill with SOC down."""
    _, ref, _, _, wall = hill_up_runs
    assert ref["motor_speed_rad_s"][-1] < 1.0
    assert 0.74 < ref["soc"][-1] < 0.78  # hill-up from 0.80: about 0.7526
    assert ref["elevation_m"][-1] > 13.0  # 8 degrees held 9.5..20.5 s at 9 m/s: ~13.8 m
    assert wall < 30.0, f"reference took {wall:.1f} s"


def test_hill_up_before_the_hill(hill_up_runs):
    """0..9.49 s (flat road, before the grade step): bevhil at 1 ms against the reference.

    Observed: SOC 7.1e-9, pack voltage 1.7e-4 V, speed 7.4e-8 rad/s.
    """
    _, ref, tr, rows, _ = hill_up_runs
    mask = ref["t_s"] < 9.5 - 1e-9
    e = _errors(ref, tr, rows, mask)
    msg = "max |bevhil - reference| on 0..9.5 s: " + _fmt(e)
    print(msg)
    assert e["soc"][0] < 1e-6, msg
    assert e["pack_voltage_v"][0] < 1e-3, msg
    assert e["motor_speed_rad_s"][0] < 1e-4, msg


def test_hill_up_whole_run(hill_up_runs):
    """The issue's criterion: SOC within 0.01 %-points, pack voltage within 10 mV, 0..30 s.

    Observed: SOC 1.55e-8, pack voltage 1.66e-4 V (5.62 s), speed 7.4e-8 rad/s. Before the
    grade-step fix (model.grade_at, see test_grade_step_is_not_read_early): pack voltage
    0.306 V at 20.51 s, 0.136 V at 9.51 s, speed 6.27e-3 rad/s at 9.50 and 20.50 s.
    """
    _, ref, tr, rows, _ = hill_up_runs
    e = _errors(ref, tr, rows)
    msg = "max |bevhil - reference| on 0..30 s: " + _fmt(e)
    print(msg)
    assert e["soc"][0] < 1e-4, msg  # 0.01 percentage points
    assert e["pack_voltage_v"][0] < 0.010, msg
    assert e["motor_speed_rad_s"][0] < 0.01, msg


def test_grade_step_is_not_read_early():
    """The k4 stage of the step 9.499 -> 9.5 s must use that step's grade (0, the left limit).

    Regression: it got 8 degrees (model.grade_at fell back to the right-continuous
    tables.interp at q == the cached segment's end), so the step carried h/6 of the hill:
    the speed was off by
    h/6 * m g sin(8 deg) (R/rho) / J_eq = 6.27e-3 rad/s right after it (measured against
    the reference: 6.272e-3 rad/s at 9.50 s and again at 20.50 s), which the driver's P term
    (1000 N*m per m/s) turned into 0.22 N*m of torque request and 0.14 V (0.31 V at 20.51 s)
    of pack voltage.
    """
    from bevhil.config import load_config
    from bevhil.integrate.rk4 import make_buffers
    from bevhil.plant import indices as ix
    from bevhil.plant.model import dynamics, prepare
    from bevhil.plant.params import build_params, initial_state
    from bevhil.sim.scenarios import get_scenario

    cfg = load_config(PAPER)
    sc = get_scenario("hill-up", "time")
    p = build_params(cfg)
    x = initial_state(cfg)
    x[ix.X_OMEGA] = 250.0
    u = np.zeros(ix.NU)
    u[ix.U_MODE] = ix.MODE_TORQUE
    u[ix.U_GRADE] = math.nan
    c, work, y = make_buffers()
    h = 1e-3
    t = 9499 * h
    assert t + h == 9.5  # the step's end lands exactly on the breakpoint in floating point
    prepare(t, x, u, p, sc.grade_x, sc.grade_rad, c)
    dynamics(t + h, x, c, p, sc.grade_x, sc.grade_rad, work[0], y, True, False)
    assert float(y[ix.Y_GRADE]) == 0.0, f"k4 stage grade {y[ix.Y_GRADE]} rad"


def test_plant_meets_criterion_with_grade_held_per_step(hill_up_runs):
    """bevhil's own RK4 plant step with the grade held over each step (u[U_GRADE]) meets the
    issue's criterion independently of the terrain-table lookup (this located the bug).

    Same loop as sim/kernel.run_offline (driver every 10 steps, output held), driven from
    Python, with the grade of each step's interval put in the override.
    Observed: SOC 1.55e-8, pack voltage 1.66e-4 V, speed 7.4e-8 rad/s.
    """
    from bevhil.integrate.rk4 import make_buffers, rk4_step
    from bevhil.plant import indices as ix
    from bevhil.plant.params import build_params, initial_state, substeps_for
    from bevhil.sim.driver import NS, driver_gains, driver_update
    from bevhil.sim.scenarios import get_scenario

    cfg, ref, _, _, _ = hill_up_runs
    sc = get_scenario("hill-up", "time")
    h = 1e-3
    every = int(round(cfg.driver.period_s / h))
    g = driver_gains(cfg)
    g[5] = every * h
    ds = np.zeros(NS)
    p = build_params(cfg)
    x = initial_state(cfg)
    u = np.zeros(ix.NU)
    u[ix.U_MODE] = ix.MODE_TORQUE
    c, work, y = make_buffers()
    nsub = substeps_for(h, cfg)
    n = int(round(sc.duration_s / h))
    got = {"soc": [], "pack_voltage_v": [], "motor_speed_rad_s": []}
    r_g = cfg.vehicle.tire_radius_m / cfg.vehicle.gear_ratio
    for i in range(n):
        t = i * h
        if i % every == 0:
            v_des = float(np.interp(t, sc.cycle_t, sc.cycle_v))
            u[ix.U_TORQUE] = driver_update(v_des, x[ix.X_OMEGA] * r_g, g, ds)
            u[ix.U_GRADE] = float(np.interp(t + 0.5 * every * h, sc.grade_x, sc.grade_rad))
            x_before = x.copy()
        rk4_step(t, h, nsub, x, u, p, sc.grade_x, sc.grade_rad, c, work, y, i % every == 0)
        if i % every == 0:
            got["soc"].append(x_before[ix.X_SOC])
            got["pack_voltage_v"].append(y[ix.Y_PACK_V])
            got["motor_speed_rad_s"].append(x_before[ix.X_OMEGA])
    e = {k: float(np.max(np.abs(np.array(v) - ref[k][:-1]))) for k, v in got.items()}
    msg = "max |bevhil (grade held per step) - reference| on 0..30 s: " + ", ".join(
        f"{k} {v:.3g}" for k, v in e.items())
    print(msg)
    assert e["soc"] < 1e-4, msg  # 0.01 percentage points
    assert e["pack_voltage_v"] < 0.010, msg
    assert e["motor_speed_rad_s"] < 1e-4, msg
