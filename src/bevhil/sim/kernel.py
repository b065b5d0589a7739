"""The offline many-steps kernel: driver + plant + recorder in one nopython loop."""

from __future__ import annotations

import numpy as np

from bevhil._jit import njit
from bevhil._raw import f64_ptr_at
from bevhil.integrate.rk4 import STEP_OK, rk4_advance_inline
from bevhil.plant.indices import (
    MODE_PACK_CURRENT,
    MODE_TORQUE,
    NU,
    NX,
    NY,
    P_GEAR,
    P_RADIUS,
    U_BRAKE_BLEND,
    U_GRADE,
    U_MODE,
    U_PACK_CURRENT,
    U_TORQUE,
    X_OMEGA,
)
from bevhil.plant.model import C_G_N, NC, dynamics, prepare
from bevhil.plant.tables import interp
from bevhil.sim.driver import driver_update
from bevhil.sim.scenarios import KIND_PACK_CURRENT
from bevhil.sim.trace import fill_trace_row


@njit
def run_offline(x, p, gx, gy, ct, cv, kind, brake_blend, g, ds, h, nsub, nsteps,
                drv_every, rec_every, out):
    """Run ``nsteps`` RK4 steps of ``h`` s from t = 0, in place on ``x``.

    Every array is C-contiguous float64 (``simulate`` makes sure). The driver (speed cycle,
    ``kind`` 0) or the current demand (``kind`` 1) is sampled every ``drv_every`` steps and
    held; a trace row is written every ``rec_every`` steps and at the end into ``out``
    (rows x NCOL). Returns ``(rows written, steps done)``; fewer steps than asked means a
    non-finite state stopped the run (rolled back to the last good state).

    The loop runs on raw pointers (bevhil._raw: no reference counting per step) into one
    block this function owns; ``x`` and the driver state ``ds`` are copied back at the end.
    """
    # one block for every vector the loop touches: fixed, short distances between them (no
    # 4 KiB aliasing between separately allocated arrays), copied in and out around the loop
    ng = gx.shape[0]
    o_c = NU + 6 * NX + NY  # u, k1..k4, x0, xr, y, c, then copies of x, p, g, ds, gx, gy
    o_x = o_c + NC
    o_p = o_x + NX
    o_g = o_p + p.shape[0]
    o_ds = o_g + g.shape[0]
    o_gx = o_ds + ds.shape[0]
    o_gy = o_gx + ng
    block = np.zeros(o_gy + ng)
    block[o_x:o_x + NX] = x
    block[o_p:o_g] = p
    block[o_g:o_ds] = g
    block[o_ds:o_gx] = ds
    block[o_gx:o_gy] = gx
    block[o_gy:] = gy
    c = f64_ptr_at(block, o_c)
    c[C_G_N] = ng
    res = _run(f64_ptr_at(block, o_x), f64_ptr_at(block, o_p), f64_ptr_at(block, o_gx),
               f64_ptr_at(block, o_gy), ct, cv, kind, brake_blend, f64_ptr_at(block, o_g),
               f64_ptr_at(block, o_ds), h, nsub, nsteps, drv_every, rec_every, out,
               f64_ptr_at(block, 0), f64_ptr_at(block, NU), f64_ptr_at(block, NU + NX),
               f64_ptr_at(block, NU + 2 * NX), f64_ptr_at(block, NU + 3 * NX),
               f64_ptr_at(block, NU + 4 * NX), f64_ptr_at(block, NU + 5 * NX),
               f64_ptr_at(block, NU + 6 * NX), c)
    x[:] = block[o_x:o_x + NX]  # the block is alive (used) until here
    ds[:] = block[o_ds:o_gx]
    return res


@njit
def _run(x, p, gx, gy, ct, cv, kind, brake_blend, g, ds, h, nsub, nsteps, drv_every,
         rec_every, out, u, k1, k2, k3, k4, x0, xr, ybuf, c):
    """:func:`run_offline`'s loop; every vector is a float64 pointer (``u`` to ``c`` zeroed)."""
    u[U_GRADE] = np.nan
    u[U_BRAKE_BLEND] = brake_blend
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
        if rk4_advance_inline(t, h, nsub, x, u, p, gx, gy, c, k1, k2, k3, k4, x0, ybuf,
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
