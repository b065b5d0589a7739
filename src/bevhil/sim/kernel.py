"""The offline many-steps kernel: driver + plant + recorder in one nopython loop."""

from __future__ import annotations

import numpy as np

from bevhil._jit import njit
from bevhil.integrate.rk4 import STEP_OK, rk4_advance
from bevhil.plant.indices import (
    MODE_PACK_CURRENT, MODE_TORQUE, NU, NX, NY, P_GEAR, P_RADIUS, U_BRAKE_BLEND, U_GRADE,
    U_MODE, U_PACK_CURRENT, U_TORQUE, X_OMEGA,
)
from bevhil.plant.model import NC, dynamics, prepare
from bevhil.plant.tables import interp
from bevhil.sim.driver import driver_update
from bevhil.sim.scenarios import KIND_PACK_CURRENT
from bevhil.sim.trace import fill_trace_row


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
    xr = np.zeros(NX)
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
        if rec:
            for j in range(NX):  # the row's state is the pre-step one
                xr[j] = x[j]
        if rk4_advance(t, h, nsub, x, u, p, gx, gy, c, k1, k2, k3, k4, xs, x0, ybuf,
                       rec) != STEP_OK:
            return rows, i
        if rec:
            # outputs at t come from the step's first stage, the state from before it
            fill_trace_row(out, rows, t, xr, u, v_des, ybuf)
            rows += 1
    t = nsteps * h
    if rows < out.shape[0]:
        v_des = interp(t, ct, cv) if kind != KIND_PACK_CURRENT else u[U_PACK_CURRENT]
        prepare(t, x, u, p, gx, gy, c)
        dynamics(t, x, c, p, gx, gy, k1, ybuf, True, False)
        fill_trace_row(out, rows, t, x, u, v_des, ybuf)
        rows += 1
    return rows, nsteps
