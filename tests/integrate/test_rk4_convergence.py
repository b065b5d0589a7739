"""RK4 on the plant: order 4 under step halving, and the current loop's stability with tau_c.

Everything goes through bevhil's kernels (``bevhil.integrate.rk4.rk4_step`` with
``make_buffers``): a sample interval H is advanced as ``rk4_step(t, H, H/h, ...)``, i.e.
H/h RK4 steps of h inside compiled code, each with its own control sample (prepare).

Why two plant problems. The current loop is I' = (I_ref - I)/tau_c, an eigenvalue -1/tau_c;
classical RK4 is stable only for h/tau_c < 2.785, so at the paper's tau_c = 1 ms the steps
h = 4 ms (and, with a real transient, the pre-asymptotic 2 ms) cannot show order 4. So:
- the issue's steps h = 4, 2, 1, 0.5 ms run on the paper car with tau_c raised to 20 ms
  (h/tau_c <= 0.2, the asymptotic range), the current starting away from its reference so
  the fast mode is excited and couples into the pack through P = V_m I_m;
- the paper's own tau_c = 1 ms runs at h = 1, 0.5, 0.25, 0.125 ms (h <= tau_c).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from bevhil.config import load_config, with_overrides
from bevhil.integrate.rk4 import STEP_NONFINITE, STEP_OK, make_buffers, rk4_step
from bevhil.plant import indices as ix
from bevhil.plant.params import build_params, initial_state, substeps_for
from bevhil.sim.scenarios import get_scenario

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper-2010.toml"

H_SAMPLE = 4e-3  # common sample grid, s (a multiple of every step tried)
T_END = 2.0
TORQUE = 60.0  # N*m at the shaft
GRADE = 0.05  # rad, via the u[U_GRADE] override
STATES = {"soc": ix.X_SOC, "v_ts": ix.X_VTS, "v_tl": ix.X_VTL, "omega": ix.X_OMEGA,
          "motor_current": ix.X_IM}


def _cfg(tau_c=None):
    cfg = load_config(PAPER)
    if tau_c is not None:
        cfg = with_overrides(cfg, motor={"current_loop_time_constant_s": tau_c})
    return cfg


def _start(cfg):
    x = initial_state(cfg)
    x[ix.X_SOC] = 0.70
    x[ix.X_VTS] = 4.0  # V, pack: a relaxing RC pair
    x[ix.X_VTL] = 1.5
    x[ix.X_OMEGA] = 150.0  # rad/s, ~5.4 m/s
    x[ix.X_IM] = 40.0  # A; the reference is 60 N*m / k = 152.5 A
    return x


def _run(cfg, h, t_end=T_END, h_sample=H_SAMPLE):
    """States at every ``h_sample`` from t = 0 with RK4 steps of ``h`` (one substep each)."""
    p = build_params(cfg)
    sc = get_scenario("hard")
    gx, gy = sc.grade_x.copy(), sc.grade_rad.copy()
    x = _start(cfg)
    u = np.zeros(ix.NU)
    u[ix.U_MODE] = ix.MODE_TORQUE
    u[ix.U_TORQUE] = TORQUE
    u[ix.U_GRADE] = GRADE
    c, work, y = make_buffers()
    nsub = int(round(h_sample / h))
    assert abs(nsub * h - h_sample) < 1e-15
    n = int(round(t_end / h_sample))
    out = np.empty((n + 1, ix.NX))
    out[0] = x
    for i in range(n):
        assert rk4_step(i * h_sample, h_sample, nsub, x, u, p, gx, gy, c, work, y,
                        False) == STEP_OK
        out[i + 1] = x
    return out


def _orders(cfg, steps, h_ref):
    ref = _run(cfg, h_ref)
    errs = {name: [] for name in STATES}
    for h in steps:
        sol = _run(cfg, h)
        for name, i in STATES.items():
            errs[name].append(float(np.max(np.abs(sol[:, i] - ref[:, i]))))
    orders = {name: [math.log2(e[j] / e[j + 1]) for j in range(len(e) - 1)]
              for name, e in errs.items()}
    return errs, orders


def _report(errs, orders, steps):
    lines = []
    for name in STATES:
        e = ", ".join(f"{v:.2e}" for v in errs[name])
        o = ", ".join(f"{v:.2f}" for v in orders[name])
        lines.append(f"{name}: e(h={[f'{h * 1e3:g}ms' for h in steps]}) = [{e}], order [{o}]")
    return "\n".join(lines)


def test_order_four_on_the_plant_issue_steps():
    """h = 4, 2, 1, 0.5 ms against h/16 of the finest (31.25 us), tau_c = 20 ms.

    Observed: orders 4.12, 4.06, 4.03-4.06 for SOC, V_ts, V_tl, motor speed and motor
    current (e.g. motor current 6.5e-4, 3.8e-5, 2.3e-6, 1.4e-7 A; SOC 1.7e-10 .. 3.6e-14).
    """
    cfg = _cfg(tau_c=0.020)
    steps = [4e-3, 2e-3, 1e-3, 0.5e-3]
    errs, orders = _orders(cfg, steps, steps[-1] / 16)
    msg = _report(errs, orders, steps)
    print(msg)
    for name in STATES:
        for o in orders[name]:
            assert 3.5 <= o <= 4.5, msg


def test_order_four_on_the_plant_paper_tau_c():
    """The paper's tau_c = 1 ms: h = 1, 0.5, 0.25, 0.125 ms (h <= tau_c) against h/16.

    Observed: orders 4.6-4.7 for the first pair (h = tau_c is pre-asymptotic: RK4's error
    at h*lambda = -1 is more than 16x that at -0.5), then 4.3 and 4.1.
    """
    cfg = _cfg()
    steps = [1e-3, 0.5e-3, 0.25e-3, 0.125e-3]
    errs, orders = _orders(cfg, steps, steps[-1] / 16)
    msg = _report(errs, orders, steps)
    print(msg)
    for name in STATES:
        assert orders[name][0] >= 3.5, msg
        for o in orders[name][1:]:
            assert 3.5 <= o <= 4.5, msg


# ---- the current loop alone --------------------------------------------------------------


def _rk4_amplification(z):
    return 1.0 + z + z * z / 2.0 + z**3 / 6.0 + z**4 / 24.0


def _current_step(cfg, h, nsub, n_steps, torque=60.0):
    """Motor current after a torque-request step at t = 0 from I = 0, every step ``h``."""
    p = build_params(cfg)
    sc = get_scenario("hard")
    x = initial_state(cfg)
    u = np.zeros(ix.NU)
    u[ix.U_MODE] = ix.MODE_TORQUE
    u[ix.U_TORQUE] = torque
    u[ix.U_GRADE] = 0.0
    c, work, y = make_buffers()
    i_ref = torque / p[ix.P_K]
    cur = [x[ix.X_IM]]
    status = []
    for i in range(n_steps):
        status.append(rk4_step(i * h, h, nsub, x, u, p, sc.grade_x, sc.grade_rad, c, work, y,
                               False))
        cur.append(x[ix.X_IM])
    return np.array(cur), i_ref, status


def test_current_step_converges_to_exp_at_order_four():
    """I(t) = I_ref (1 - exp(-t/tau_c)) exactly; RK4 error over 0..5 tau_c shrinks at order 4.

    Observed (I_ref = 152.5 A): max errors 1.09 A (h = tau_c), 4.4e-2, 2.3e-3, 1.3e-4,
    7.5e-6 A (h = tau_c/16), orders 4.61, 4.30, 4.15, 4.08 (the first pair is pre-asymptotic).
    """
    cfg = _cfg()
    tau = cfg.motor.current_loop_time_constant_s
    errs = []
    for k in range(5):
        h = tau / 2**k
        n = 5 * 2**k
        cur, i_ref, status = _current_step(cfg, h, 1, n)
        assert all(s == STEP_OK for s in status)
        t = h * np.arange(n + 1)
        exact = i_ref * (1.0 - np.exp(-t / tau))
        errs.append(float(np.max(np.abs(cur - exact))))
    orders = [math.log2(errs[j] / errs[j + 1]) for j in range(len(errs) - 1)]
    msg = f"errors {['%.2e' % e for e in errs]} A, orders {['%.2f' % o for o in orders]}"
    print(msg)
    for o in orders[1:]:
        assert 3.5 <= o <= 4.5, msg
    assert orders[0] >= 3.5, msg


@pytest.mark.parametrize("ratio", [1.0, 0.5, 0.25])
def test_current_step_bounded_for_h_up_to_tau(ratio):
    """For h <= tau_c the current error shrinks every step by exactly RK4's R(-h/tau_c)
    (0.375 at h = tau_c, the decay per tau_c is R^(tau_c/h) <= 0.375 for every h <= tau_c),
    never overshoots, and the current settles on I_ref."""
    cfg = _cfg()
    tau = cfg.motor.current_loop_time_constant_s
    h = ratio * tau
    cur, i_ref, status = _current_step(cfg, h, 1, int(40 / ratio))
    assert all(s == STEP_OK for s in status)
    err = cur - i_ref
    amp = err[1:12] / err[:11]
    r = _rk4_amplification(-ratio)
    np.testing.assert_allclose(amp, r, rtol=1e-9)
    assert 0.0 < r < 1.0 and r ** (1.0 / ratio) <= 0.375 + 1e-15
    assert np.all(cur <= i_ref + 1e-9)  # monotone approach, no overshoot
    assert abs(err[-1]) < 1e-9 * i_ref


def test_substeps_for_raises_substeps_above_tau():
    cfg = _cfg()
    assert cfg.motor.current_loop_time_constant_s == 1e-3
    assert substeps_for(10e-3, cfg) == 10
    assert substeps_for(1e-3, cfg) == 1
    assert substeps_for(0.5e-3, cfg) == 1
    assert substeps_for(2.5e-3, cfg) == 3


def test_100hz_step_without_substeps_diverges_and_substeps_fix_it():
    """h = 10 ms = 10 tau_c: with one substep the current error grows by R(-10) = 291 per
    step until the state is non-finite (the step is rolled back); with substeps_for's 10
    substeps it decays by R(-1)^10 = 5.5e-5 per step."""
    cfg = _cfg()
    h = 10e-3
    r10 = _rk4_amplification(-10.0)
    assert r10 == pytest.approx(291.0, abs=0.1)
    cur, i_ref, status = _current_step(cfg, h, 1, 200)
    err = cur - i_ref
    # the instability is real (from the third step the exploding speed moves the max-power
    # window prepare clips I_ref to, so only the first two ratios are the pure mode)
    np.testing.assert_allclose(err[1:3] / err[:2], r10, rtol=1e-9)
    assert abs(err[5]) > 1e10 * abs(err[0])
    assert STEP_NONFINITE in status, "expected the divergence to reach a non-finite state"
    first_bad = status.index(STEP_NONFINITE)
    assert all(s == STEP_OK for s in status[:first_bad])
    assert all(s == STEP_NONFINITE for s in status[first_bad:])  # rolled back, stays stuck

    nsub = substeps_for(h, cfg)
    assert nsub == 10
    cur, i_ref, status = _current_step(cfg, h, nsub, 100)
    assert all(s == STEP_OK for s in status)
    err = cur - i_ref
    np.testing.assert_allclose(err[1:3] / err[:2], _rk4_amplification(-1.0) ** 10, rtol=1e-6)
    assert abs(err[-1]) < 1e-9 * i_ref


def test_plant_wrapper_at_100hz_is_stable():
    """``Plant(cfg, 10 ms)`` picks the substeps itself: 100 steps of a 60 N*m request settle
    the current on T/k and keep every state finite."""
    from bevhil.sim.plant import Plant

    cfg = _cfg()
    pl = Plant(cfg, 10e-3)
    assert pl.substeps == 10
    pl.set_grade_override(0.0)
    pl.command(ix.MODE_TORQUE, torque_nm=60.0)
    for _ in range(100):
        assert pl.step()
    assert np.all(np.isfinite(pl.x))
    assert pl.x[ix.X_IM] == pytest.approx(60.0 / pl.p[ix.P_K], rel=1e-9)
