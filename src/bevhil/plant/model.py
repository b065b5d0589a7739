"""The composed powertrain: battery -> converter -> DC PM motor -> gear -> vehicle.

A plant step has two parts, as in the real converter, whose controller is digital:

``prepare`` (once per step, at the step's start, like the converter's control sample)
    computes into ``c`` the limits and the motor current reference, held over the step:
    1. pack current window [I_lo, I_hi]: SOC guards and the maximum-power point E/(2R)
       (always), and when ``p[P_LIMITS_ON]`` the pack current ratings, the cell voltage
       window and the converter current rating;
    2. that window as pack power (and the converter power rating) turned into a motor
       current window through the steady-state power balance (converter.py);
    3. the current reference (torque: T/k; speed: a PI sampled each step; off: 0) clipped to
       it and, with limits on, to the motor's peak current and peak power;
    4. the friction brake's share of a negative torque the motor cannot give.
    It also samples the six cell functions with their SOC derivatives (battery.py) so the
    stages evaluate them as a first-order Taylor series in SOC about the step's start: over
    one 1 ms step SOC moves < 1e-5, so the neglected term 1/2 f'' dSOC^2 is below 1e-12
    relative (docs/model.md), far under RK4's own error.

    ``c`` also carries two things from one step to the next: the cell exponentials
    (battery.cell_params_cached) and the terrain segment the last step started in. Start
    from a zeroed ``c``; after changing a terrain table in place call
    :func:`forget_terrain`.

``dynamics`` (each RK4 stage) evaluates the continuous equations: the pack current for the
motor-side power in closed form, the two RC circuits and SOC, the current loop, eq. 1-3 for
the shaft and the vehicle, and the energy accounts. With ``exact`` it evaluates the cell
functions at the stage's own SOC instead (used by the solve_ivp reference and tests).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from numba import types
from numba.extending import overload

from bevhil._jit import JIT_OPTIONS, njit
from bevhil.plant.battery import (
    EXP_CACHE_N,
    cell_params_cached,
    cell_params_taylor,
    pack_current_for_power,
)
from bevhil.plant.converter import converter_loss, motor_current_window
from bevhil.plant.indices import *  # noqa: F401,F403  (named indices are the API here)
from bevhil.plant.motor import terminal_voltage
from bevhil.plant.tables import interp_n, segment_n
from bevhil.plant.vehicle import equivalent_inertia, road_forces

if TYPE_CHECKING:  # annotations only
    import numpy as np

# ---- the per-step control sample c ----
C_S0 = 0  # SOC the Taylor series is taken about
C_VOC = 1  # pack open-circuit voltage and d/dSOC, V
C_DVOC = 2
C_RS = 3  # pack series resistance and d/dSOC, ohm
C_DRS = 4
C_ATS = 5  # 1 / C_ts,pack and d/dSOC, 1/F
C_DATS = 6
C_BTS = 7  # 1 / (R_ts C_ts) and d/dSOC, 1/s
C_DBTS = 8
C_ATL = 9
C_DATL = 10
C_BTL = 11
C_DBTL = 12
C_GTS = 13  # 1 / R_ts,pack, 1/ohm (loss account)
C_GTL = 14
C_IREF = 15  # motor current reference, A
C_FBRAKE = 16  # friction-brake force magnitude, N
C_ILO = 17  # pack current window, A
C_IHI = 18
C_FLAGS = 19  # flags raised by prepare
C_DZ = 20  # speed-loop integrator rate over this step, A/s
C_GRADE = 21  # grade override (NaN = table), rad
C_INV_JEQ = 22  # 1 / equivalent inertia, 1/(kg m^2)
C_PCUR = 23  # pack current demand (battery-only mode), A
C_MODE = 24
C_INV_TAU = 25  # 1 / tau_c, 1/s
C_DSOC = 26  # -1 / (N_p * capacity), 1/(A s)
C_R_G = 27  # tyre radius / gear ratio, m
C_G_LO = 28  # the terrain-table segment the step starts in: [lo, hi) in t (s) or position (m)
C_G_HI = 29
C_G_A0 = 30  # grade at lo, rad, and slope per s or per m
C_G_SLOPE = 31
C_G_SIN = 32  # sin of the grade when the segment is flat
C_CV_TS = 33  # -1/2 (d a_ts/dSOC) / a_ts^2 at the step's start (capacitance-change account)
C_CV_TL = 34
C_G_N = 35  # terrain-table length, set by kernels that pass the table as pointers
C_EXP = 36  # the cell exponentials carried between steps (battery.cell_params_cached)
C_TMP = C_EXP + EXP_CACHE_N  # 12 slots of scratch for the exact cell functions
NC = C_TMP + 12


def grade_len(gx, c):  # pragma: no cover - replaced by the overload in compiled code
    """Number of terrain-table points: ``len(gx)`` for an array, ``c[C_G_N]`` for a pointer."""
    return len(gx)


# numba's stubs type jit_options as a TypedDict without cache, which overload passes on to jit
@overload(grade_len, jit_options=JIT_OPTIONS)  # type: ignore[arg-type]
def _grade_len(gx, c):
    if isinstance(gx, types.Array):
        return lambda gx, c: gx.shape[0]
    return lambda gx, c: int(c[C_G_N])


def forget_terrain(c: np.ndarray) -> None:
    """Drop the terrain segment cached in ``c``: call after changing a table in place."""
    c[C_G_LO] = 0.0
    c[C_G_HI] = 0.0


@njit
def _grade_segment(q, gx, gy, c):
    """Cache the table segment holding ``q`` in ``c`` so stages inside it skip the lookup.

    The cache is kept across steps: a step that starts in the segment already cached
    (``lo <= q < hi``; a zeroed ``c`` caches nothing) looks nothing up. Whoever changes the
    table in place calls :func:`forget_terrain`.
    """
    if c[C_G_LO] <= q < c[C_G_HI]:
        return
    n = grade_len(gx, c)
    if n == 1 or q < gx[0]:
        c[C_G_LO] = -math.inf
        c[C_G_HI] = gx[0] if n > 1 else math.inf
        c[C_G_A0] = gy[0]
        c[C_G_SLOPE] = 0.0
    elif q >= gx[n - 1]:
        c[C_G_LO] = gx[n - 1]
        c[C_G_HI] = math.inf
        c[C_G_A0] = gy[n - 1]
        c[C_G_SLOPE] = 0.0
    else:
        lo = segment_n(q, gx, n)
        c[C_G_LO] = gx[lo]
        c[C_G_HI] = gx[lo + 1]
        c[C_G_A0] = gy[lo]
        c[C_G_SLOPE] = (gy[lo + 1] - gy[lo]) / (gx[lo + 1] - gx[lo])
    c[C_G_SIN] = math.sin(c[C_G_A0])


@njit(inline="always")
def grade_at(q, gx, gy, c):
    """(grade rad, sin grade) at ``q`` (s or m): from the cached segment when inside it.

    The segment the step started in is closed at its end: a stage at exactly the end of the
    step (t + h on a table breakpoint) takes the left limit, so a terrain step that falls on
    a step boundary is integrated exactly on both sides instead of leaking 1/6 of the new
    grade into the step before it.
    """
    if c[C_G_LO] <= q <= c[C_G_HI]:
        if c[C_G_SLOPE] == 0.0:
            return c[C_G_A0], c[C_G_SIN]
        a = c[C_G_A0] + c[C_G_SLOPE] * (q - c[C_G_LO])
        return a, math.sin(a)
    a = interp_n(q, gx, gy, grade_len(gx, c))
    return a, math.sin(a)


@njit
def _pack_coeffs(ns, npar, c, base):
    """Pack-scaled coefficients (value, d/dSOC) from the cell functions in ``c[C_TMP:]``.

    Returns the cell's ``(1/R_ts, 1/R_tl, dC_ts/dSOC, dC_tl/dSOC)`` for the loss and
    capacitance-change accounts. Four reciprocals serve all twelve values."""
    o = C_TMP
    voc, dvoc, rs, drs, rts, drts, cts, dcts, rtl, drtl, ctl, dctl = (
        c[o], c[o + 1], c[o + 2], c[o + 3], c[o + 4], c[o + 5], c[o + 6], c[o + 7], c[o + 8],
        c[o + 9], c[o + 10], c[o + 11])
    sr = ns / npar
    g_ts = 1.0 / rts
    g_tl = 1.0 / rtl
    e_ts = 1.0 / cts
    e_tl = 1.0 / ctl
    c[base + 0] = ns * voc
    c[base + 1] = ns * dvoc
    c[base + 2] = sr * rs
    c[base + 3] = sr * drs
    c[base + 4] = sr * e_ts
    c[base + 5] = -sr * dcts * (e_ts * e_ts)
    b = g_ts * e_ts  # 1 / (R_ts C_ts)
    c[base + 6] = b
    c[base + 7] = -(drts * cts + rts * dcts) * (b * b)
    c[base + 8] = sr * e_tl
    c[base + 9] = -sr * dctl * (e_tl * e_tl)
    b = g_tl * e_tl
    c[base + 10] = b
    c[base + 11] = -(drtl * ctl + rtl * dctl) * (b * b)
    return g_ts, g_tl, dcts, dctl


@njit
def prepare(t, x, u, p, gx, gy, c):
    """The per-step control sample (limits, current reference, cell coefficients) into ``c``."""
    flags = 0
    ns = p[P_NS]
    npar = p[P_NP]
    limits = p[P_LIMITS_ON] > 0.5
    soc = x[X_SOC]
    s = min(max(soc, 0.0), 1.0)
    c[C_S0] = s
    cell_params_cached(s, c, C_TMP, c, C_EXP)
    g_ts, g_tl, dcts, dctl = _pack_coeffs(ns, npar, c, C_VOC)
    if p[P_R_RISE] != 0.0:  # a weak cell string (docs/faults.md): the pack's R_s is higher
        c[C_RS] *= 1.0 + p[P_R_RISE]
        c[C_DRS] *= 1.0 + p[P_R_RISE]
    inv_sr = npar / ns
    c[C_GTS] = inv_sr * g_ts
    c[C_GTL] = inv_sr * g_tl
    # -1/2 (da/dSOC) / a^2 with a = sr / C: = 1/2 (dC/dSOC) / sr
    c[C_CV_TS] = 0.5 * dcts * inv_sr
    c[C_CV_TL] = 0.5 * dctl * inv_sr
    r_s = c[C_RS]
    inv_rs = 1.0 / r_s
    e_th = c[C_VOC] - x[X_VTS] - x[X_VTL]

    # 1. pack current window
    i_hi = 0.5 * e_th * inv_rs
    i_lo = -math.inf
    if soc <= p[P_SOC_MIN]:
        i_hi = 0.0
        flags |= FLAG_SOC_LOW
    if soc >= p[P_SOC_MAX]:
        i_lo = 0.0
        flags |= FLAG_SOC_HIGH
    if limits:
        v_i_hi = (e_th - ns * p[P_VCELL_MIN]) * inv_rs
        v_i_lo = (e_th - ns * p[P_VCELL_MAX]) * inv_rs
        rate_hi = min(p[P_IDIS_MAX], p[P_CONV_IMAX])
        rate_lo = -min(p[P_ICHG_MAX], p[P_CONV_IMAX])
        if v_i_hi < min(i_hi, rate_hi):
            flags |= FLAG_VCELL_LOW
        if v_i_lo > max(i_lo, rate_lo):
            flags |= FLAG_VCELL_HIGH
        i_hi = min(i_hi, v_i_hi, rate_hi)
        i_lo = max(i_lo, v_i_lo, rate_lo)
    if p[P_IP_CAP] > 0.0:  # a derated converter: its pack-side current capped
        i_hi = min(i_hi, p[P_IP_CAP])
        i_lo = max(i_lo, -p[P_IP_CAP])
        flags |= FLAG_CONV_LIMIT
    i_hi = max(i_hi, 0.0)
    i_lo = min(i_lo, 0.0)
    if p[P_CONTACTOR_OPEN] != 0.0:  # the contactor is open: no pack current either way
        i_hi = 0.0
        i_lo = 0.0
        flags |= FLAG_CONTACTOR_OPEN
    c[C_IHI] = i_hi
    c[C_ILO] = i_lo
    p_hi = (e_th - r_s * i_hi) * i_hi
    p_lo = -math.inf if math.isinf(i_lo) else (e_th - r_s * i_lo) * i_lo
    if limits:
        p_hi = min(p_hi, p[P_CONV_PMAX])
        p_lo = max(p_lo, -p[P_CONV_PMAX])

    # 2. motor current window from the pack-side power window
    k = p[P_K]
    omega = x[X_OMEGA]
    im_lo, im_hi = motor_current_window(
        p_lo, p_hi, k * omega, p[P_RA] + p[P_CONV_C], p[P_CONV_B], p[P_CONV_A])

    # 3. motor current reference
    mode = u[U_MODE]
    c[C_MODE] = mode
    i_unsat = 0.0
    err_w = 0.0
    if mode == MODE_TORQUE:
        i_unsat = u[U_TORQUE] / k
    elif mode == MODE_SPEED:
        err_w = u[U_SPEED] - omega
        i_unsat = p[P_SPD_KP] * err_w + x[X_ZSPD]
    m_lo = im_lo
    m_hi = im_hi
    if p[P_IM_CAP] > 0.0:  # a derated motor: its current capped
        if m_hi > p[P_IM_CAP]:
            m_hi = p[P_IM_CAP]
        if m_lo < -p[P_IM_CAP]:
            m_lo = -p[P_IM_CAP]
    if limits:
        ipk = p[P_IPEAK]
        if omega != 0.0:
            ipk = min(ipk, p[P_PPEAK] / (k * abs(omega)))
        m_hi = min(m_hi, ipk)
        m_lo = max(m_lo, -ipk)
    i_ref = i_unsat
    if i_ref > m_hi:
        i_ref = m_hi
        flags |= FLAG_MOTOR_LIMIT if m_hi < im_hi else FLAG_POWER_LIMIT
    elif i_ref < m_lo:
        i_ref = m_lo
        flags |= FLAG_MOTOR_LIMIT if m_lo > im_lo else FLAG_POWER_LIMIT
    c[C_IREF] = i_ref
    # speed-loop integrator, conditional anti-windup
    c[C_DZ] = 0.0
    if mode == MODE_SPEED and not ((i_unsat > m_hi and err_w > 0.0)
                                   or (i_unsat < m_lo and err_w < 0.0)):
        c[C_DZ] = p[P_SPD_KI] * err_w

    # 4. friction brake takes the negative torque the motor cannot give
    f_brake = 0.0
    if u[U_BRAKE_BLEND] > 0.5 and mode == MODE_TORQUE:
        short_nm = u[U_TORQUE] - k * i_ref
        if short_nm < 0.0:
            f_brake = min(-short_nm * p[P_GEAR] / p[P_RADIUS], p[P_BRAKE_MAX])
    if p[P_BRAKE_STUCK] > 0.0:  # a stuck (dragging) brake, on top of any blended braking
        f_brake += p[P_BRAKE_STUCK]
    c[C_FBRAKE] = f_brake
    c[C_GRADE] = u[U_GRADE]
    c[C_PCUR] = u[U_PACK_CURRENT]
    c[C_INV_JEQ] = 1.0 / equivalent_inertia(p[P_JA], p[P_MASS], p[P_RADIUS], p[P_GEAR])
    c[C_INV_TAU] = 1.0 / p[P_TAU_I]
    c[C_DSOC] = -1.0 / (npar * p[P_CAP_AS] * (1.0 - p[P_CAP_FADE]))
    c[C_R_G] = p[P_RADIUS] / p[P_GEAR]
    _grade_segment(x[X_POS] if p[P_GRADE_BY_DIST] > 0.5 else t, gx, gy, c)
    c[C_FLAGS] = float(flags)


@njit(inline="always")
def dynamics(t, x, c, p, gx, gy, dx, y, write_y, exact):
    """Derivatives of ``x`` into ``dx`` at time ``t`` (s) for the held sample ``c``.

    With ``write_y`` also the outputs into ``y``. No allocation. Returns the derivatives of
    the ``NX_READ`` states the right-hand side reads (what :func:`dynamics_at` returns).
    """
    return dynamics_at(t, x[X_SOC], x[X_VTS], x[X_VTL], x[X_IM], x[X_OMEGA], x[X_POS], c, p,
                       gx, gy, dx, y, write_y, exact)


@njit(inline="always")
def dynamics_at(t, soc, vts, vtl, im, omega, pos, c, p, gx, gy, dx, y, write_y, exact):
    """:func:`dynamics` at the read states given as scalars (SOC, V_ts, V_tl, I, omega,
    position): RK4 forms its stage states in registers instead of memory. Returns
    ``(dSOC, dV_ts, dV_tl, dI, domega, v)``, also written into ``dx`` with the rest."""
    ns = p[P_NS]
    k = p[P_K]
    ra = p[P_RA]
    la = p[P_LA]
    conv_a = p[P_CONV_A]
    conv_b = p[P_CONV_B]
    conv_c = p[P_CONV_C]
    i_ref = c[C_IREF]
    i_lo = c[C_ILO]
    i_hi = c[C_IHI]
    f_brake_mag = c[C_FBRAKE]
    r_g = c[C_R_G]
    s = min(max(soc, 0.0), 1.0)
    if exact:
        npar = p[P_NP]
        o = C_TMP
        cell_params_taylor(s, c, o)
        voc = ns * c[o]
        sr = ns / npar
        r_s = sr * c[o + 2] * (1.0 + p[P_R_RISE])
        a_ts = sr / c[o + 6]
        b_ts = 1.0 / (c[o + 4] * c[o + 6])
        a_tl = sr / c[o + 10]
        b_tl = 1.0 / (c[o + 8] * c[o + 10])
        g_ts = 1.0 / (sr * c[o + 4])
        g_tl = 1.0 / (sr * c[o + 8])
        cv_ts = -0.5 * (-sr * c[o + 7] / (c[o + 6] * c[o + 6])) / (a_ts * a_ts)
        cv_tl = -0.5 * (-sr * c[o + 11] / (c[o + 10] * c[o + 10])) / (a_tl * a_tl)
    else:
        ds = s - c[C_S0]
        voc = c[C_VOC] + c[C_DVOC] * ds
        r_s = c[C_RS] + c[C_DRS] * ds
        a_ts = c[C_ATS] + c[C_DATS] * ds
        b_ts = c[C_BTS] + c[C_DBTS] * ds
        a_tl = c[C_ATL] + c[C_DATL] * ds
        b_tl = c[C_BTL] + c[C_DBTL] * ds
        g_ts = c[C_GTS]
        g_tl = c[C_GTL]
        cv_ts = c[C_CV_TS]  # an energy account only: its step-start value is enough
        cv_tl = c[C_CV_TL]
    e_th = voc - vts - vtl

    # current loop (motor.current_derivative), motor voltage (eq. 2), converter, pack current
    di = (i_ref - im) * c[C_INV_TAU]
    vm = terminal_voltage(im, di, omega, ra, la, k)
    p_conv = converter_loss(im, conv_a, conv_b, conv_c)
    flags = 0
    if c[C_MODE] == MODE_PACK_CURRENT:
        ip = c[C_PCUR]
        p_pack = (e_th - r_s * ip) * ip
    else:
        p_pack = vm * im + p_conv
        ip, feasible = pack_current_for_power(e_th, r_s, p_pack)
        if not feasible:
            flags |= FLAG_POWER_LIMIT
    if ip > i_hi:
        ip = i_hi
        flags |= FLAG_PACK_I_LIMIT
    elif ip < i_lo:
        ip = i_lo
        flags |= FLAG_PACK_I_LIMIT
    v_t = e_th - r_s * ip
    dsoc = ip * c[C_DSOC]

    # mechanics (eqs. 1 and 3)
    v = omega * r_g
    alpha = c[C_GRADE]
    if alpha != alpha:  # NaN: from the terrain table
        alpha, sin_a = grade_at(pos if p[P_GRADE_BY_DIST] > 0.5 else t, gx, gy, c)
    else:
        sin_a = math.sin(alpha)
    mass = p[P_MASS]
    f_grav = mass * p[P_G] * sin_a
    f_res = 0.0
    if p[P_CRR] > 0.0 or p[P_CDA] > 0.0:
        f_grav, f_res = road_forces(v, alpha, mass, p[P_G], p[P_CRR], p[P_CDA],
                                    p[P_RHO_AIR], p[P_V_EPS])
    f_brake = 0.0
    if f_brake_mag > 0.0:
        f_brake = f_brake_mag * math.tanh(v / p[P_V_EPS])
    tau_load = (f_grav + f_res + f_brake) * r_g
    inv_jeq = c[C_INV_JEQ]
    dz = c[C_DZ]

    dvts = a_ts * ip - b_ts * vts
    dvtl = a_tl * ip - b_tl * vtl
    domega = (k * im - tau_load) * inv_jeq
    dx[X_SOC] = dsoc
    dx[X_VTS] = dvts
    dx[X_VTL] = dvtl
    dx[X_IM] = di
    dx[X_OMEGA] = domega
    dx[X_POS] = v
    dx[X_ELEV] = v * sin_a
    dx[X_ZSPD] = dz
    dx[X_E_PACK] = v_t * ip
    dx[X_E_CU] = ra * im * im
    dx[X_E_CONV] = p_conv
    dx[X_E_BRAKE] = f_brake * v
    dx[X_E_RES] = f_res * v
    dx[X_E_BATT] = r_s * ip * ip + vts * vts * g_ts + vtl * vtl * g_tl
    dx[X_E_CHEM] = voc * ip
    # C = 1/a, so 1/2 (dC/dt) V^2 = -1/2 (da/dSOC) dSOC/dt V^2 / a^2
    dx[X_E_CVAR] = dsoc * (cv_ts * vts * vts + cv_tl * vtl * vtl)

    if write_y:
        y[Y_PACK_V] = v_t
        y[Y_PACK_I] = ip
        y[Y_MOTOR_V] = vm
        y[Y_MOTOR_I] = im
        y[Y_OMEGA] = omega
        y[Y_TORQUE] = k * im
        y[Y_SPEED] = v
        y[Y_GRADE] = alpha
        y[Y_I_REF] = i_ref
        y[Y_FLAGS] = float(flags | int(c[C_FLAGS]))
        y[Y_IDIS_LIM] = i_hi
        y[Y_ICHG_LIM] = -i_lo
        y[Y_BRAKE_F] = f_brake_mag
        y[Y_P_PACK] = p_pack
        y[Y_VOC] = voc
        y[Y_VCELL] = v_t / ns
        y[Y_P_CONV] = p_conv
        y[Y_E_CAP] = 0.5 * (vts * vts / a_ts + vtl * vtl / a_tl)
    return dsoc, dvts, dvtl, di, domega, v


@njit
def evaluate(t, x, u, p, gx, gy, c, dx, y):
    """Control sample, derivatives and outputs at one point (tests, recorders)."""
    prepare(t, x, u, p, gx, gy, c)
    dynamics(t, x, c, p, gx, gy, dx, y, True, False)
