"""The offline many-steps kernel: driver + plant + recorder in one nopython loop."""

from __future__ import annotations

import numpy as np

from bevhil._jit import njit
from bevhil.integrate.rk4 import STEP_OK, rk4_step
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
def _record(row, t, x, u, v_des, ybuf):
    """One trace row from the state and the outputs ``ybuf`` at ``t``."""
    row[0] = t
    row[1] = x[X_SOC]
    row[2] = ybuf[Y_PACK_V]
    row[3] = ybuf[Y_PACK_I]
    row[4] = ybuf[Y_MOTOR_V]
    row[5] = ybuf[Y_MOTOR_I]
    row[6] = ybuf[Y_OMEGA]
    row[7] = ybuf[Y_TORQUE]
    row[8] = ybuf[Y_SPEED]
    row[9] = v_des
    row[10] = x[X_POS]
    row[11] = x[X_ELEV]
    row[12] = ybuf[Y_GRADE]
    row[13] = u[U_TORQUE]
    row[14] = ybuf[Y_BRAKE_F]
    row[15] = ybuf[Y_VCELL]
    row[16] = x[X_VTS]
    row[17] = x[X_VTL]
    row[18] = x[X_E_PACK]
    row[19] = x[X_E_CU]
    row[20] = x[X_E_CONV]
    row[21] = x[X_E_BRAKE]
    row[22] = x[X_E_RES]
    row[23] = ybuf[Y_FLAGS]
    row[24] = x[X_E_BATT]
    row[25] = x[X_E_CHEM]
    row[26] = x[X_E_CVAR]
    row[27] = ybuf[Y_E_CAP]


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
    work = np.zeros((6, NX))
    ybuf = np.zeros(NY)
    c = np.zeros(NC)
    if kind == KIND_PACK_CURRENT:
        u[U_MODE] = MODE_PACK_CURRENT
    else:
        u[U_MODE] = MODE_TORQUE
    rows = 0
    v_des = 0.0
    r_over_g = p[P_RADIUS] / p[P_GEAR]
    for i in range(nsteps):
        t = i * h
        if i % drv_every == 0:
            v_des = interp(t, ct, cv)
            if kind == KIND_PACK_CURRENT:
                u[U_PACK_CURRENT] = v_des
            else:
                u[U_TORQUE] = driver_update(v_des, x[X_OMEGA] * r_over_g, g, ds)
        rec = i % rec_every == 0
        if rk4_step(t, h, nsub, x, u, p, gx, gy, c, work, ybuf, rec) != STEP_OK:
            return rows, i
        if rec:
            # outputs at t come from the step's first stage; the state row is the pre-step
            # state, still in work[5]
            _record(out[rows], t, work[5], u, v_des, ybuf)
            rows += 1
    t = nsteps * h
    if rows < out.shape[0]:
        v_des = interp(t, ct, cv) if kind != KIND_PACK_CURRENT else u[U_PACK_CURRENT]
        prepare(t, x, u, p, gx, gy, c)
        dynamics(t, x, c, p, gx, gy, work[0], ybuf, True, False)
        _record(out[rows], t, x, u, v_des, ybuf)
        rows += 1
    return rows, nsteps
