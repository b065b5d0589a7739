"""The offline many-steps kernel: driver + plant + recorder in one nopython loop."""

from __future__ import annotations

import numpy as np

from bevhil._jit import njit
from bevhil.integrate.rk4 import STEP_OK, rk4_advance
from bevhil.plant.indices import (
    MODE_PACK_CURRENT, MODE_TORQUE, NU, NX, NY, P_GEAR, P_RADIUS, U_BRAKE_BLEND, U_GRADE,
    U_MODE, U_PACK_CURRENT, U_TORQUE, X_E_BRAKE, X_E_CONV, X_E_CU, X_E_PACK, X_E_RES, X_ELEV,
    X_OMEGA, X_POS, X_SOC, X_E_BATT, X_E_CHEM, X_E_CVAR, Y_E_CAP, X_VTL, X_VTS, Y_BRAKE_F, Y_FLAGS, Y_GRADE, Y_MOTOR_I, Y_MOTOR_V,
    Y_OMEGA, Y_PACK_I, Y_PACK_V, Y_SPEED, Y_TORQUE, Y_VCELL,
)
from bevhil.plant.model import NC, dynamics, prepare
from bevhil.plant.tables import interp
from bevhil.sim.driver import driver_update
from bevhil.sim.scenarios import KIND_PACK_CURRENT


@njit
def _record(out, r, t, x, u, v_des, ybuf):
    """Trace row ``r`` of ``out`` from the state and the outputs ``ybuf`` at ``t``."""
    out[r, 0] = t
    out[r, 1] = x[X_SOC]
    out[r, 2] = ybuf[Y_PACK_V]
    out[r, 3] = ybuf[Y_PACK_I]
    out[r, 4] = ybuf[Y_MOTOR_V]
    out[r, 5] = ybuf[Y_MOTOR_I]
    out[r, 6] = ybuf[Y_OMEGA]
    out[r, 7] = ybuf[Y_TORQUE]
    out[r, 8] = ybuf[Y_SPEED]
    out[r, 9] = v_des
    out[r, 10] = x[X_POS]
    out[r, 11] = x[X_ELEV]
    out[r, 12] = ybuf[Y_GRADE]
    out[r, 13] = u[U_TORQUE]
    out[r, 14] = ybuf[Y_BRAKE_F]
    out[r, 15] = ybuf[Y_VCELL]
    out[r, 16] = x[X_VTS]
    out[r, 17] = x[X_VTL]
    out[r, 18] = x[X_E_PACK]
    out[r, 19] = x[X_E_CU]
    out[r, 20] = x[X_E_CONV]
    out[r, 21] = x[X_E_BRAKE]
    out[r, 22] = x[X_E_RES]
    out[r, 23] = ybuf[Y_FLAGS]
    out[r, 24] = x[X_E_BATT]
    out[r, 25] = x[X_E_CHEM]
    out[r, 26] = x[X_E_CVAR]
    out[r, 27] = ybuf[Y_E_CAP]


@njit
def run_offline(x, p, gx, gy, ct, cv, kind, brake_blend, g, ds, h, nsub, nsteps,
                drv_every, rec_every, out):
    """Run ``nsteps`` RK4 steps of ``h`` s from t = 0, in place on ``x``.

    The driver (speed cycle, ``kind`` 0) or the current demand (``kind`` 1) is sampled every
    ``drv_every`` steps and held; a trace row is written every ``rec_every`` steps and at the
    end into ``out`` (rows x NCOL). Returns ``(rows written, steps done)``; fewer steps than
    asked means a non-finite state stopped the run (rolled back to the last good state).
    """
    u = np.zeros(NU)
    u[U_GRADE] = np.nan
    u[U_BRAKE_BLEND] = brake_blend
    k1 = np.zeros(NX)
    k2 = np.zeros(NX)
    k3 = np.zeros(NX)
    k4 = np.zeros(NX)
    xs = np.zeros(NX)
    x0 = np.zeros(NX)
    ybuf = np.zeros(NY)
    c = np.zeros(NC)
    if kind == KIND_PACK_CURRENT:
        u[U_MODE] = MODE_PACK_CURRENT
    else:
        u[U_MODE] = MODE_TORQUE
    rows = 0
    v_des = 0.0
    r_over_g = p[P_RADIUS] / p[P_GEAR]
    drv_left = 0  # countdowns instead of i % every: no integer division per step
    rec_left = 0
    for i in range(nsteps):
        t = i * h
        if drv_left == 0:
            drv_left = drv_every
            v_des = interp(t, ct, cv)
            if kind == KIND_PACK_CURRENT:
                u[U_PACK_CURRENT] = v_des
            else:
                u[U_TORQUE] = driver_update(v_des, x[X_OMEGA] * r_over_g, g, ds)
        drv_left -= 1
        rec = rec_left == 0
        if rec:
            rec_left = rec_every
        rec_left -= 1
        if rk4_advance(t, h, nsub, x, u, p, gx, gy, c, k1, k2, k3, k4, xs, x0, ybuf,
                       rec) != STEP_OK:
            return rows, i
        if rec:
            # outputs at t come from the step's first stage; the state row is the pre-step
            # state, kept in x0
            _record(out, rows, t, x0, u, v_des, ybuf)
            rows += 1
    t = nsteps * h
    if rows < out.shape[0]:
        v_des = interp(t, ct, cv) if kind != KIND_PACK_CURRENT else u[U_PACK_CURRENT]
        prepare(t, x, u, p, gx, gy, c)
        dynamics(t, x, c, p, gx, gy, k1, ybuf, True, False)
        _record(out, rows, t, x, u, v_des, ybuf)
        rows += 1
    return rows, nsteps
