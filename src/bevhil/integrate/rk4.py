"""Fixed-step classical Runge-Kutta (RK4) on the plant, in place, no allocation.

Each (sub)step takes the control sample (:func:`~bevhil.plant.model.prepare`) at its start
and holds it over its four stages. ``work`` is a preallocated ``(6, NX)`` float64 array:
rows 0-3 hold k1..k4 (k1 ends as the step's weighted increment), row 4 is spare (stage
states live in registers), row 5 the state at the start of the step (for the roll-back
guard). ``c`` is the control-sample buffer (NC), ``y`` the outputs (NY). Hot loops pass the
rows as separate vectors (:func:`rk4_advance`), or raw pointers (bevhil._raw), so they make
no array views and no reference-count traffic.
"""

from __future__ import annotations

import math

import numpy as np

from bevhil._jit import njit
from bevhil.plant.indices import (
    FLAG_NONFINITE,
    NX,
    NY,
    X_IM,
    X_OMEGA,
    X_POS,
    X_SOC,
    X_VTL,
    X_VTS,
    Y_FLAGS,
)
from bevhil.plant.indices import NP as NP_
from bevhil.plant.indices import NU as NU_
from bevhil.plant.model import C_IREF, NC, dynamics, dynamics_at, prepare

STEP_OK = 0
STEP_NONFINITE = 1  # the step produced a non-finite state; it was rolled back


def make_buffers() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Preallocated (c, work, y) for :func:`rk4_step` and :func:`plant_step`."""
    return np.zeros(NC), np.zeros((6, NX)), np.zeros(NY)


@njit(inline="always")
def rk4_substep(t, h, x, u, p, gx, gy, c, k1, k2, k3, k4, y, write_y, quasi_static):
    """One RK4 step of size ``h`` (s) from ``t``; ``x`` advanced in place. Returns False,
    leaving ``x`` unchanged, if a stage gave a non-finite derivative.

    ``k1``..``k4`` are scratch vectors (NX). The stage states of the ``NX_READ`` entries the
    right-hand side reads are formed in registers (``dynamics_at``). With ``write_y`` the
    outputs at ``t`` (the first stage) are written into ``y``. With ``quasi_static`` the
    current loop is taken as settled (I = I_ref, so I' = 0 over the step): the sweeps' fast
    option, which needs no substeps for the 1 ms current loop (docs/sweep.md gives its error).
    """
    prepare(t, x, u, p, gx, gy, c)
    if quasi_static:
        x[X_IM] = c[C_IREF]
    s0, v0, l0, i0, w0, q0 = x[X_SOC], x[X_VTS], x[X_VTL], x[X_IM], x[X_OMEGA], x[X_POS]
    hh = 0.5 * h
    ds, dv, dl, di, dw, dq = dynamics_at(t, s0, v0, l0, i0, w0, q0, c, p, gx, gy, k1, y,
                                         write_y, False)
    ds, dv, dl, di, dw, dq = dynamics_at(
        t + hh, s0 + hh * ds, v0 + hh * dv, l0 + hh * dl, i0 + hh * di, w0 + hh * dw,
        q0 + hh * dq, c, p, gx, gy, k2, y, False, False)
    ds, dv, dl, di, dw, dq = dynamics_at(
        t + hh, s0 + hh * ds, v0 + hh * dv, l0 + hh * dl, i0 + hh * di, w0 + hh * dw,
        q0 + hh * dq, c, p, gx, gy, k3, y, False, False)
    dynamics_at(t + h, s0 + h * ds, v0 + h * dv, l0 + h * dl, i0 + h * di, w0 + h * dw,
                q0 + h * dq, c, p, gx, gy, k4, y, False, False)
    finite = True
    for i in range(NX):  # the increment into k1; an OR-reduction, no serial sum
        d = k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]
        k1[i] = d
        finite &= math.isfinite(d)
    if not finite:  # NaN or inf in any stage: leave x as it was
        return False
    for i in range(NX):
        x[i] += h / 6.0 * k1[i]
    return True


def _rk4_advance(t, h, nsub, x, u, p, gx, gy, c, k1, k2, k3, k4, x0, y, write_y,
                quasi_static=False):
    """Advance ``x`` by ``h`` seconds in ``nsub`` equal RK4 substeps, in place.

    ``k1``..``k4``, ``x0`` are scratch vectors (NX), passed separately so a hot loop makes
    no array views. Guards: SOC is clamped to [0, 1]; if a stage gives a non-finite
    derivative the step is not taken (with substeps, rolled back to its start, kept in
    ``x0``) and ``STEP_NONFINITE`` is returned (the caller goes to its safe state);
    otherwise ``STEP_OK``. With ``write_y``,
    ``y`` holds the outputs at ``t``.
    """
    if nsub > 1:  # a later substep's failure rolls back the earlier ones too
        for i in range(NX):
            x0[i] = x[i]
    hs = h / nsub
    for j in range(nsub):
        if not rk4_substep(t + j * hs, hs, x, u, p, gx, gy, c, k1, k2, k3, k4, y,
                           write_y and j == 0, quasi_static):
            if j > 0:
                for m in range(NX):
                    x[m] = x0[m]
            return STEP_NONFINITE
    if x[X_SOC] < 0.0:
        x[X_SOC] = 0.0
    elif x[X_SOC] > 1.0:
        x[X_SOC] = 1.0
    return STEP_OK


rk4_advance = njit(_rk4_advance)
#: the same, inlined into the caller by numba: the offline many-steps loop uses it (about
#: 20 ns a step less than a call); everyone else calls the one compiled copy above
rk4_advance_inline = njit(inline="always")(_rk4_advance)


@njit
def rk4_step(t, h, nsub, x, u, p, gx, gy, c, work, y, write_y, quasi_static=False):
    """:func:`rk4_advance` with the scratch vectors as the rows of ``work`` (6, NX)."""
    return rk4_advance(t, h, nsub, x, u, p, gx, gy, c, work[0], work[1], work[2], work[3],
                       work[5], y, write_y, quasi_static)


@njit
def plant_step(t, h, nsub, x, u, p, gx, gy, c, work, y):
    """The real-time loop's call: one step from ``t``, then the outputs ``y`` at ``t + h``.

    Returns the :func:`rk4_step` status; on ``STEP_NONFINITE`` the state is the last good
    one and ``y[Y_FLAGS]`` carries ``FLAG_NONFINITE``.
    """
    status = rk4_step(t, h, nsub, x, u, p, gx, gy, c, work, y, False)
    prepare(t + h, x, u, p, gx, gy, c)
    dynamics(t + h, x, c, p, gx, gy, work[0], y, True, False)
    if status != STEP_OK:
        y[Y_FLAGS] = float(int(y[Y_FLAGS]) | FLAG_NONFINITE)
    return status


# ---- one packed buffer: the real-time loop's call from Python ----
# numba's dispatcher wraps every array argument of a call from Python in a small
# reference-count record (a malloc and a free per argument per call). The real-time loop
# therefore keeps all plant arrays in one float64 buffer and passes only that.
def packed_layout(ngrade: int) -> dict[str, tuple[int, int]]:
    """Offsets and lengths in the packed buffer: x, u, p, c, work (6*NX), y, gx, gy."""
    sizes = (("x", NX), ("u", NU_), ("p", NP_), ("c", NC), ("work", 6 * NX), ("y", NY),
             ("gx", ngrade), ("gy", ngrade))
    out, off = {}, 0
    for name, n in sizes:
        out[name] = (off, n)
        off += n
    out["total"] = (off, 0)
    return out


@njit
def plant_step_packed(t, h, nsub, ngrade, buf):
    """:func:`plant_step` on the arrays packed in ``buf`` (layout :func:`packed_layout`)."""
    from_ = 0
    x = buf[from_:from_ + NX]
    from_ += NX
    u = buf[from_:from_ + NU_]
    from_ += NU_
    p = buf[from_:from_ + NP_]
    from_ += NP_
    c = buf[from_:from_ + NC]
    from_ += NC
    work = buf[from_:from_ + 6 * NX].reshape((6, NX))
    from_ += 6 * NX
    y = buf[from_:from_ + NY]
    from_ += NY
    gx = buf[from_:from_ + ngrade]
    from_ += ngrade
    gy = buf[from_:from_ + ngrade]
    return plant_step(t, h, nsub, x, u, p, gx, gy, c, work, y)


# ---- the same step with no array argument at all ----
# Even one array argument costs a numba runtime record (a malloc and a free) per call from
# Python. The real-time loop passes the packed buffer's address instead; the Plant owns the
# buffer and keeps it alive for as long as the address is used.
from numba import carray as _carray  # noqa: E402

from bevhil._raw import address_as_f64_ptr  # noqa: E402


@njit
def plant_step_at(t, h, nsub, ngrade, nbuf, addr):
    """:func:`plant_step_packed` on the float64 buffer of ``nbuf`` values at address
    ``addr`` (``buf.ctypes.data``): a call from Python with no array argument."""
    buf = _carray(address_as_f64_ptr(addr), (nbuf,))
    return plant_step_packed(t, h, nsub, ngrade, buf)

