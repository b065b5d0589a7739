"""Batched kernels: many configurations in one call, one row of ``P`` per configuration.

Every kernel here takes a parameter matrix ``P`` (n x NP, rows from
:func:`~bevhil.plant.params.build_params`), initial states ``X0`` (n x NX) and writes only
row ``i`` of its outputs for configuration ``i``: each configuration has its own state,
inputs and scratch (allocated once per configuration, not per step), so the ``prange``
iterations share nothing writable.

Two flavours of each driver loop:

``*_parallel``  ``njit(parallel=True)``, ``prange`` over configurations (the CLI default).
``*_serial``    plain ``njit`` loop (for Dask tasks: numba's default threading layer must not
                be entered from several threads at once, and a Dask worker already owns a core).

Two plant variants (``qs`` flag):

full (``qs`` False)   exactly :func:`bevhil.integrate.rk4.rk4_step`, the closed current loop
                      ``I' = (I_ref - I)/tau_c`` integrated with substeps <= tau_c; a batched
                      cycle run equals :func:`bevhil.sim.offline.simulate` bit for bit.
quasi-static (True)   the current loop is taken as settled: at each substep's control sample
                      ``I = I_ref`` (so ``I' = 0`` over the substep and ``L_a I'`` drops out of
                      the motor voltage). That removes the 1 ms mode, so one substep per
                      10 ms step is stable and accurate; docs/sweep.md gives the measured
                      agreement with the full model.

Units: SI throughout (s, m/s, rad/s, rad, N*m, J).
"""

from __future__ import annotations

import numpy as np
from numba import prange

from bevhil._jit import njit
from bevhil.integrate.rk4 import STEP_OK, rk4_step
from bevhil.plant.indices import (
    MODE_TORQUE,
    NU,
    NX,
    NY,
    P_GEAR,
    P_RADIUS,
    U_BRAKE_BLEND,
    U_GRADE,
    U_MODE,
    U_TORQUE,
    X_E_BRAKE,
    X_E_CHEM,
    X_E_CONV,
    X_E_CU,
    X_E_PACK,
    X_E_RES,
    X_IM,
    X_OMEGA,
    X_POS,
    X_SOC,
)
from bevhil.plant.model import C_IREF, NC, dynamics, prepare
from bevhil.plant.tables import interp
from bevhil.sim.driver import NS as NDS
from bevhil.sim.driver import driver_update

# ---- cycle outputs CY[i, :] ----
CY_STEPS = 0  # steps done (< asked: a non-finite state stopped the run)
CY_E_PACK = 1  # pack terminal energy, J (net of regeneration)
CY_E_CHEM = 2  # chemical energy out of the capacity circuit, J
CY_DIST = 3  # distance, m
CY_SOC0 = 4
CY_SOC1 = 5
CY_MAX_ERR = 6  # largest |v_des - v| at the driver samples, m/s
CY_E_BRAKE = 7  # friction brake, J
CY_E_RES = 8  # rolling + aero, J
CY_E_CU = 9  # motor copper, J
CY_E_CONV = 10  # converter, J
NCY = 11

# ---- acceleration outputs AC[i, :] (the crossing times go to TA[i, :]) ----
AC_STEPS = 0  # steps done
AC_V_END = 1  # speed at the end of the run, m/s
NAC = 2

# ---- steady-state outputs ST[i, :] ----
ST_TOP = 0  # top speed, m/s (inf: tractive force exceeds resistance at every speed)
ST_GRADE = 1  # largest grade angle holding the given speed, rad (nan: not even on the flat)
ST_ACC0 = 2  # net acceleration at rest on the flat at full torque, m/s^2 (sanity)
NST = 3


@njit
def _step(t, h, nsub, x, u, p, gx, gy, c, work, y, qs):
    return rk4_step(t, h, nsub, x, u, p, gx, gy, c, work, y, False, qs)


@njit
def cycle_one(x, p, g, blend, gx, gy, ct, cv, h, nsub, nsteps, drv_every, qs, cy):
    """One drive cycle from t = 0 (driver + plant, as ``run_offline`` without recording).

    ``x`` is advanced in place; ``g`` the driver gains (``driver_gains``, period set to the
    real sample period); summary into ``cy`` (CY_*).
    """
    u = np.zeros(NU)
    u[U_GRADE] = np.nan
    u[U_BRAKE_BLEND] = blend
    u[U_MODE] = MODE_TORQUE
    work = np.zeros((6, NX))
    ybuf = np.zeros(NY)
    c = np.zeros(NC)
    ds = np.zeros(NDS)
    r_over_g = p[P_RADIUS] / p[P_GEAR]
    cy[CY_SOC0] = x[X_SOC]
    e_pack0 = x[X_E_PACK]
    e_chem0 = x[X_E_CHEM]
    pos0 = x[X_POS]
    max_err = 0.0
    done = nsteps
    for i in range(nsteps):
        t = i * h
        if i % drv_every == 0:
            v_des = interp(t, ct, cv)
            v = x[X_OMEGA] * r_over_g
            err = abs(v_des - v)
            if err > max_err:
                max_err = err
            u[U_TORQUE] = driver_update(v_des, v, g, ds)
        if _step(t, h, nsub, x, u, p, gx, gy, c, work, ybuf, qs) != STEP_OK:
            done = i
            break
    cy[CY_STEPS] = done
    cy[CY_E_PACK] = x[X_E_PACK] - e_pack0
    cy[CY_E_CHEM] = x[X_E_CHEM] - e_chem0
    cy[CY_DIST] = x[X_POS] - pos0
    cy[CY_SOC1] = x[X_SOC]
    cy[CY_MAX_ERR] = max_err
    cy[CY_E_BRAKE] = x[X_E_BRAKE]
    cy[CY_E_RES] = x[X_E_RES]
    cy[CY_E_CU] = x[X_E_CU]
    cy[CY_E_CONV] = x[X_E_CONV]


@njit
def accel_one(x, p, torque, h, nsub, max_steps, qs, targets, ta, ac):
    """Full-torque run from rest on the flat: times (s) to the ``targets`` speeds (m/s,
    ascending) into ``ta`` (nan: not reached within ``max_steps``), linearly interpolated
    between steps. Torque mode at ``torque`` N*m; the plant's limits as configured."""
    gx = np.zeros(1)
    gy = np.zeros(1)
    u = np.zeros(NU)
    u[U_GRADE] = 0.0
    u[U_MODE] = MODE_TORQUE
    u[U_TORQUE] = torque
    work = np.zeros((6, NX))
    ybuf = np.zeros(NY)
    c = np.zeros(NC)
    r_over_g = p[P_RADIUS] / p[P_GEAR]
    m = targets.shape[0]
    for k in range(m):
        ta[k] = np.nan
    k = 0
    v_prev = x[X_OMEGA] * r_over_g
    done = max_steps
    for i in range(max_steps):
        if _step(i * h, h, nsub, x, u, p, gx, gy, c, work, ybuf, qs) != STEP_OK:
            done = i
            break
        v = x[X_OMEGA] * r_over_g
        while k < m and v >= targets[k]:
            frac = (targets[k] - v_prev) / (v - v_prev) if v > v_prev else 1.0
            ta[k] = (i + frac) * h
            k += 1
        if k == m:
            done = i + 1
            break
        v_prev = v
    ac[AC_STEPS] = done
    ac[AC_V_END] = x[X_OMEGA] * r_over_g


@njit
def net_accel(v, alpha, x0, p, torque, x, u, c, dx, y, gx, gy):
    """Vehicle acceleration (m/s^2) at speed ``v`` on grade ``alpha`` at full torque, with
    the current loop settled (I = I_ref) and the pack state of ``x0`` (at rest: RC relaxed).
    The plant's own prepare/dynamics, so every limit and loss is the simulator's."""
    for i in range(x0.shape[0]):
        x[i] = x0[i]
    r_over_g = p[P_RADIUS] / p[P_GEAR]
    x[X_OMEGA] = v / r_over_g
    u[U_MODE] = MODE_TORQUE
    u[U_TORQUE] = torque
    u[U_GRADE] = alpha
    prepare(0.0, x, u, p, gx, gy, c)
    x[X_IM] = c[C_IREF]
    dynamics(0.0, x, c, p, gx, gy, dx, y, False, False)
    return dx[X_OMEGA] * r_over_g


@njit
def steady_one(x0, p, torque, v_grade, v_cap, alpha_max, st):
    """Top speed (net_accel = 0 on the flat, bisection on v in [0, v_cap]; inf if the car
    still accelerates at ``v_cap``) and gradeability at ``v_grade`` (bisection on the grade
    in [0, alpha_max]; nan if ``v_grade`` cannot be held on the flat)."""
    x = np.zeros(NX)
    u = np.zeros(NU)
    c = np.zeros(NC)
    dx = np.zeros(NX)
    y = np.zeros(NY)
    gx = np.zeros(1)
    gy = np.zeros(1)
    st[ST_ACC0] = net_accel(0.0, 0.0, x0, p, torque, x, u, c, dx, y, gx, gy)
    if net_accel(v_cap, 0.0, x0, p, torque, x, u, c, dx, y, gx, gy) > 0.0:
        st[ST_TOP] = np.inf
    elif st[ST_ACC0] <= 0.0:
        st[ST_TOP] = 0.0
    else:
        lo = 0.0
        hi = v_cap
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            if net_accel(mid, 0.0, x0, p, torque, x, u, c, dx, y, gx, gy) > 0.0:
                lo = mid
            else:
                hi = mid
            if hi - lo <= 1e-9 * hi:
                break
        st[ST_TOP] = 0.5 * (lo + hi)
    if net_accel(v_grade, 0.0, x0, p, torque, x, u, c, dx, y, gx, gy) < 0.0:
        st[ST_GRADE] = np.nan
    elif net_accel(v_grade, alpha_max, x0, p, torque, x, u, c, dx, y, gx, gy) >= 0.0:
        st[ST_GRADE] = alpha_max
    else:
        lo = 0.0
        hi = alpha_max
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            if net_accel(v_grade, mid, x0, p, torque, x, u, c, dx, y, gx, gy) >= 0.0:
                lo = mid
            else:
                hi = mid
            if hi - lo <= 1e-12:
                break
        st[ST_GRADE] = lo


# ---- drivers over configurations -----------------------------------------------------------
# The bodies are identical; only range/prange and the parallel flag differ.

@njit(parallel=True)
def cycle_parallel(X0, P, G, BLEND, NSUB, gx, gy, ct, cv, h, nsteps, drv_every, qs, CY):
    """``cycle_one`` for every row; ``X0`` is copied (not advanced)."""
    for i in prange(P.shape[0]):
        x = X0[i].copy()
        cycle_one(x, P[i], G[i], BLEND[i], gx, gy, ct, cv, h, NSUB[i], nsteps, drv_every, qs,
                  CY[i])


@njit
def cycle_serial(X0, P, G, BLEND, NSUB, gx, gy, ct, cv, h, nsteps, drv_every, qs, CY):
    for i in range(P.shape[0]):
        x = X0[i].copy()
        cycle_one(x, P[i], G[i], BLEND[i], gx, gy, ct, cv, h, NSUB[i], nsteps, drv_every, qs,
                  CY[i])


@njit
def _metrics_row(i, X0, P, G, BLEND, NSUB, TORQUE, gx, gy, ct, cv, h, nsteps, drv_every, qs,
                 targets, accel_steps, v_grade, v_cap, alpha_max, CY, TA, AC, ST):
    """Every experiment for row ``i``: drive cycle, acceleration run, steady state."""
    x = X0[i].copy()
    cycle_one(x, P[i], G[i], BLEND[i], gx, gy, ct, cv, h, NSUB[i], nsteps, drv_every, qs,
              CY[i])
    x = X0[i].copy()
    accel_one(x, P[i], TORQUE[i], h, NSUB[i], accel_steps, qs, targets, TA[i], AC[i])
    steady_one(X0[i], P[i], TORQUE[i], v_grade, v_cap, alpha_max, ST[i])


@njit(parallel=True)
def metrics_parallel(X0, P, G, BLEND, NSUB, TORQUE, gx, gy, ct, cv, h, nsteps, drv_every, qs,
                     targets, accel_steps, v_grade, v_cap, alpha_max, CY, TA, AC, ST):
    """All experiments for every row: drive cycle, acceleration run, steady state."""
    for i in prange(P.shape[0]):
        _metrics_row(i, X0, P, G, BLEND, NSUB, TORQUE, gx, gy, ct, cv, h, nsteps, drv_every,
                     qs, targets, accel_steps, v_grade, v_cap, alpha_max, CY, TA, AC, ST)


@njit
def metrics_serial(X0, P, G, BLEND, NSUB, TORQUE, gx, gy, ct, cv, h, nsteps, drv_every, qs,
                   targets, accel_steps, v_grade, v_cap, alpha_max, CY, TA, AC, ST):
    for i in range(P.shape[0]):
        _metrics_row(i, X0, P, G, BLEND, NSUB, TORQUE, gx, gy, ct, cv, h, nsteps, drv_every,
                     qs, targets, accel_steps, v_grade, v_cap, alpha_max, CY, TA, AC, ST)


@njit(parallel=True)
def steady_parallel(X0, P, TORQUE, v_grade, v_cap, alpha_max, ST):
    """``steady_one`` for every row (top speed and gradeability)."""
    for i in prange(P.shape[0]):
        steady_one(X0[i], P[i], TORQUE[i], v_grade, v_cap, alpha_max, ST[i])


@njit
def steady_serial(X0, P, TORQUE, v_grade, v_cap, alpha_max, ST):
    for i in range(P.shape[0]):
        steady_one(X0[i], P[i], TORQUE[i], v_grade, v_cap, alpha_max, ST[i])
