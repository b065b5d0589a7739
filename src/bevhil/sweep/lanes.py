"""Structure-of-arrays kernels: ``W`` configurations advanced together, one lane each.

The drive-cycle and full-torque runs of :mod:`bevhil.sweep.batch` rewritten for the vector
units: a *tile* of ``W`` configurations keeps every per-configuration quantity as a row of
``W`` values (state, parameters, cell exponentials, driver state) in local arrays of
constant shape, and each RK4 substep is one loop over the ``W`` lanes whose body is
straight-line code: branches are selects with both arms computed first, no loads under a
condition, no ``math.isinf``/``isfinite`` (they become ``llvm.is.fpclass``), no ``x**n``
(numba's integer power is a loop). Local tiles matter: on argument arrays
each row pair needs a run-time alias check and LLVM gives up; on a tile of constant shape
every row offset is a compile-time constant.

What the compiler makes of it (numba 0.68.1, LLVM 22; docs/sweep.md, "The vector units"):
the whole substep loop vectorizes, 8 doubles a vector on AVX-512 (:func:`_prefer_512_bit`),
4 with AVX2. What had stopped it was numba's builtin ``min``/``max`` on floats: each is a
call to a separately compiled overload, and LLVM's loop vectorizer ("call instruction cannot
be vectorized") ran before those calls were inlined. Here they are :func:`_fmin` /
:func:`_fmax`, the same selects written out. libm's ``tanh`` is a call too, and there is no
vector math library (numba's SVML path needs an SVML-patched llvmlite, which the PyPI wheels
are not): :func:`_tanh` calls it as the intrinsic ``llvm.tanh.f64``, which the vectorizer
takes and the backend splits back into libm calls, one per lane (same values).

One compiled copy of the same source per arithmetic and plant (``exact`` and ``qs``
constants in each, LLVM folds the selects on them; the fast quasi-static copy leaves the
current loop out, docs/sweep.md): the exact tiles (``*_exact`` drivers) compute
:func:`bevhil.plant.model.prepare` / ``dynamics_at`` and
:func:`bevhil.integrate.rk4.rk4_substep` operation for operation, for torque mode (the only
mode the sweep's experiments use); the fast ones (the default drivers) use reciprocals of
per-configuration constants, one division for the cell's five reciprocals,
:func:`_tanh_poly`, a 4x cell-exponential cache reach and fused multiply-adds, within
docs/sweep.md's tolerance (1e-8 relative on every metric; where the plant is
ill-conditioned :func:`bevhil.sweep.metrics.run_kernels` redoes a configuration exactly).
How both differ from the plant in how, not what, they compute:

- ``tanh`` (the smoothed sign of rolling resistance and friction brake) is computed in
  every stage and selected where the plant calls it under a branch;
- ``n_s / n_p`` and ``torque / k`` are computed once per configuration or per driver update
  and kept in tile rows (the same divisions, the same bits);
- the cell exponentials are refreshed in a scalar pass before the vector loop, with the same
  rule as :func:`bevhil.plant.battery.cell_params_cached` (bit-identical values), for the
  lanes due only;
- the grade is a function of time only, so its sin and cos at every stage time are
  computed once per call for all tiles (:func:`_grade_table`; the terrain cache of
  ``prepare``, same values). Grade-by-distance terrain would need
  a table search per lane: :func:`supported` says so and the caller uses ``batch``.
- the plant's E_BATT and E_CVAR accounts are not carried, but their rates are computed in
  each stage as the plant computes them, so that a step whose increment of either is not
  finite stops the lane as it stops the plant (it happens next to an empty battery).

So an exact lane equals the row kernels bit for bit (tests/sweep/test_lanes.py), and through
them ``simulate()`` for the full plant; a configuration's result does not depend on its
tile.

Units: SI throughout (s, m/s, rad/s, rad, N*m, J).
"""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import prange
from numba.core import cgutils, types

from bevhil._jit import intrinsic, njit
from bevhil.plant.battery import EXP_CACHE_REACH, _cell_exps, _exp_small
from bevhil.plant.indices import (
    P_BRAKE_MAX,
    P_CAP_AS,
    P_CDA,
    P_CONV_A,
    P_CONV_B,
    P_CONV_C,
    P_CONV_IMAX,
    P_CONV_PMAX,
    P_CRR,
    P_G,
    P_GEAR,
    P_ICHG_MAX,
    P_IDIS_MAX,
    P_IPEAK,
    P_JA,
    P_K,
    P_LA,
    P_LIMITS_ON,
    P_MASS,
    P_NP,
    P_NS,
    P_PPEAK,
    P_RA,
    P_RADIUS,
    P_RHO_AIR,
    P_SOC_MAX,
    P_SOC_MIN,
    P_TAU_I,
    P_V_EPS,
    P_VCELL_MAX,
    P_VCELL_MIN,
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
    X_VTL,
    X_VTS,
)
from bevhil.plant.model import NC, _grade_segment, grade_at
from bevhil.plant.tables import interp
from bevhil.plant.vehicle import equivalent_inertia
from bevhil.sim.driver import D_KAW, D_KD, D_KI, D_KP, D_PERIOD, D_TMAX
from bevhil.sweep.batch import (
    AC_STEPS,
    AC_V_END,
    CY_DIST,
    CY_E_BRAKE,
    CY_E_CHEM,
    CY_E_CONV,
    CY_E_CU,
    CY_E_PACK,
    CY_E_RES,
    CY_MAX_ERR,
    CY_SOC0,
    CY_SOC1,
    CY_STEPS,
)

W = 32  # lanes per tile (4 AVX-512 or 8 AVX2 vectors)
#: the exact tiles advance only the first ``VEC * ceil(cnt / VEC)`` lanes of a tile of
#: ``cnt`` configurations (one AVX-512 vector of doubles, two AVX2 ones): a redo of a few
#: configurations costs its own lanes, not a whole tile (docs/sweep.md, "Tolerance")
VEC = 8

# ---- tile rows: state T ----
T_SOC, T_VTS, T_VTL, T_IM, T_OMEGA, T_POS = 0, 1, 2, 3, 4, 5
T_EPACK, T_ECU, T_ECONV, T_EBRAKE, T_ERES, T_ECHEM = 6, 7, 8, 9, 10, 11
NT = 12
#: the plant state entries each tile row holds
T_FROM_X = (X_SOC, X_VTS, X_VTL, X_IM, X_OMEGA, X_POS, X_E_PACK, X_E_CU, X_E_CONV,
            X_E_BRAKE, X_E_RES, X_E_CHEM)

# ---- tile rows: per-lane constants K (from p, as prepare computes them) ----
(K_NS, K_NP, K_SOCMIN, K_SOCMAX, K_VCMIN, K_VCMAX, K_RATE_HI, K_RATE_LO, K_LIM, K_PMAX,
 K_K, K_RA, K_LA, K_CA, K_CB, K_CC, K_IPEAK, K_PPEAK, K_GEAR, K_RADIUS, K_BRAKEMAX, K_MASS,
 K_G, K_CRR, K_CDA, K_RHO, K_VEPS, K_INVJEQ, K_INVTAU, K_DSOC, K_RG, K_ROAD, K_BLEND,
 K_TORQUE, K_SR, K_IUNSAT, K_INVSR, K_INVVEPS, K_GR) = range(39)
NK = 39

# ---- tile rows: cell exponentials E (battery.cell_params_cached's cache) ----
E_VALID, E_REF, E_VOC, E_RS, E_RTS, E_CTS, E_RTL, E_CTL = range(8)
NE = 8

# ---- tile rows: driver and bookkeeping M ----
(M_INT, M_PREV_V, M_HAVE_PREV, M_KP, M_KI, M_KD, M_TMAX, M_KAW, M_DT, M_MAXERR, M_ALIVE,
 M_DONE, M_VPREV) = range(13)
NM = 13

INF = math.inf
#: |x| > BIG stands for isinf(x): a comparison LLVM does not turn into llvm.is.fpclass (which
#: does not vectorize); no physical quantity here comes near 1e308
BIG = 1e308

#: the fast tiles' cell-exponential cache reach (SOC): 4x battery's, so a quarter of the
#: libm exp refreshes (the cycle kernel on UDDS at 0.1 s: 1.16x); the series stay below
#: 2e-19 truncation (|z| <= 35 * 2e-4 = 7e-3 for degree 6, <= 2^-5 for R_tl's degree 8)
FAST_CACHE_REACH = 4.0 * EXP_CACHE_REACH


def supported(grade_by_distance: bool) -> bool:
    """Whether the lane kernels run this cycle: terrain indexed by time (or flat)."""
    return not grade_by_distance


@njit
def _load_tile(lo, cnt, X0, P, TORQUE, BLEND, T, K, E, M):
    """Tile rows for configurations lo..lo+cnt-1; lanes past ``cnt`` repeat the last one."""
    for j in range(W):
        i = lo + min(j, cnt - 1)
        x = X0[i]
        p = P[i]
        for r in range(NT):
            T[r, j] = x[T_FROM_X[r]]
        K[K_NS, j] = p[P_NS]
        K[K_NP, j] = p[P_NP]
        K[K_SOCMIN, j] = p[P_SOC_MIN]
        K[K_SOCMAX, j] = p[P_SOC_MAX]
        K[K_VCMIN, j] = p[P_VCELL_MIN]
        K[K_VCMAX, j] = p[P_VCELL_MAX]
        K[K_RATE_HI, j] = min(p[P_IDIS_MAX], p[P_CONV_IMAX])
        K[K_RATE_LO, j] = -min(p[P_ICHG_MAX], p[P_CONV_IMAX])
        K[K_LIM, j] = 1.0 if p[P_LIMITS_ON] > 0.5 else 0.0
        K[K_PMAX, j] = p[P_CONV_PMAX]
        K[K_K, j] = p[P_K]
        K[K_RA, j] = p[P_RA]
        K[K_LA, j] = p[P_LA]
        K[K_CA, j] = p[P_CONV_A]
        K[K_CB, j] = p[P_CONV_B]
        K[K_CC, j] = p[P_CONV_C]
        K[K_IPEAK, j] = p[P_IPEAK]
        K[K_PPEAK, j] = p[P_PPEAK]
        K[K_GEAR, j] = p[P_GEAR]
        K[K_RADIUS, j] = p[P_RADIUS]
        K[K_BRAKEMAX, j] = p[P_BRAKE_MAX]
        K[K_MASS, j] = p[P_MASS]
        K[K_G, j] = p[P_G]
        K[K_CRR, j] = p[P_CRR]
        K[K_CDA, j] = p[P_CDA]
        K[K_RHO, j] = p[P_RHO_AIR]
        K[K_VEPS, j] = p[P_V_EPS]
        K[K_INVJEQ, j] = 1.0 / equivalent_inertia(p[P_JA], p[P_MASS], p[P_RADIUS], p[P_GEAR])
        K[K_INVTAU, j] = 1.0 / p[P_TAU_I]
        K[K_DSOC, j] = -1.0 / (p[P_NP] * p[P_CAP_AS])
        K[K_RG, j] = p[P_RADIUS] / p[P_GEAR]
        K[K_ROAD, j] = 1.0 if (p[P_CRR] > 0.0 or p[P_CDA] > 0.0) else 0.0
        K[K_BLEND, j] = BLEND[i]
        K[K_TORQUE, j] = TORQUE[i]
        K[K_SR, j] = p[P_NS] / p[P_NP]
        K[K_INVSR, j] = p[P_NP] / p[P_NS]
        K[K_IUNSAT, j] = TORQUE[i] / p[P_K]
        K[K_INVVEPS, j] = 1.0 / p[P_V_EPS]
        K[K_GR, j] = p[P_GEAR] / p[P_RADIUS]
        for r in range(NE):
            E[r, j] = 0.0
        for r in range(NM):
            M[r, j] = 0.0
        M[M_ALIVE, j] = 1.0


@njit(inline="always")
def _refresh_exps(T, E, R, exact):
    """Re-evaluate the six cell exponentials of lanes whose SOC left the cache's reach
    (battery.cell_params_cached's rule; the fast tiles with FAST_CACHE_REACH). In two
    passes: the lanes due (a few every few dozen steps) are gathered into ``R`` first, then
    only those call exp. In one loop LLVM vectorizes the lane loop, speculates the six exps
    for every lane (scalarized libm calls, 192 a substep) and masks the stores: a quarter
    of the kernel's time. The gather is scalar code (a store at a moving index), so it
    runs only where a vectorized count says a lane is due: most substeps none is."""
    reach = EXP_CACHE_REACH if exact else FAST_CACHE_REACH
    due = 0
    for j in range(W):
        s = _fmin(_fmax(T[T_SOC, j], 0.0), 1.0)
        keep = (E[E_VALID, j] == 1.0) & (abs(s - E[E_REF, j]) <= reach)
        due += 0 if keep else 1
    if due == 0:
        return
    n = 0
    for j in range(W):
        s = _fmin(_fmax(T[T_SOC, j], 0.0), 1.0)
        keep = (E[E_VALID, j] == 1.0) & (abs(s - E[E_REF, j]) <= reach)
        R[n] = j
        n += 0 if keep else 1
    for q in range(n):
        j = R[q]
        s = _fmin(_fmax(T[T_SOC, j], 0.0), 1.0)
        e_voc, e_rs, e_rts, e_cts, e_rtl, e_ctl = _cell_exps(s)
        E[E_VALID, j] = 1.0 if s == s else 0.0
        E[E_REF, j] = s
        E[E_VOC, j] = e_voc
        E[E_RS, j] = e_rs
        E[E_RTS, j] = e_rts
        E[E_CTS, j] = e_cts
        E[E_RTL, j] = e_rtl
        E[E_CTL, j] = e_ctl


@intrinsic
def _prefer_512_bit(typingctx):
    """Give the function being compiled LLVM's ``"prefer-vector-width"="512"``: where the
    CPU has AVX-512, the lane loops then use 8 doubles a vector instead of the 4 that LLVM's
    tuning for recent Intel cores prefers (their 512-bit units clock down on long stretches
    of heavy code; here the substep is latency-bound and 8 lanes per chain measured 1.2x,
    docs/sweep.md). Elsewhere a no-op. llvmlite's attribute set accepts only keywords, so
    the string attribute goes in through ``set.add``."""
    def codegen(context, builder, sig, args):
        set.add(builder.function.attributes, '"prefer-vector-width"="512"')
        return context.get_dummy_value()

    return types.none(), codegen


@intrinsic
def _tanh(typingctx, x):
    """libm's ``tanh`` (what numba's ``math.tanh`` calls) as the LLVM intrinsic
    ``llvm.tanh.f64``: the loop vectorizer takes an intrinsic (and the backend splits the
    vector call back into libm calls, so the values are the plant's bit for bit), while a
    plain call to ``tanh`` stops it (no vector library: numba's SVML needs an SVML-patched
    llvmlite, docs/sweep.md)."""
    if not isinstance(x, types.Float):
        return None

    def codegen(context, builder, sig, args):
        v = context.cast(builder, args[0], sig.args[0], types.float64)
        fnty = ir.FunctionType(ir.DoubleType(), [ir.DoubleType()])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.tanh.f64")
        return builder.call(fn, [v])

    return types.float64(x), codegen


_SHIFT = 6755399441055744.0  # 1.5 * 2^52: x + _SHIFT rounds x to an integer in its low bits


@intrinsic
def _pow2_shifted(typingctx, sh):
    """2.0**k from ``sh = k + 1.5 * 2^52`` (|k| < 1022): the integer difference of the bit
    patterns of ``sh`` and 1.5 * 2^52 is k, added to 1023 and shifted into the exponent
    field (bitcast, sub, add, shl: vectorizes)."""
    if not isinstance(sh, types.Float):
        return None

    def codegen(context, builder, sig, args):
        i64 = ir.IntType(64)
        v = context.cast(builder, args[0], sig.args[0], types.float64)
        k = builder.sub(builder.bitcast(v, i64), ir.Constant(i64, 0x4338000000000000))
        bits = builder.shl(builder.add(k, ir.Constant(i64, 1023)), ir.Constant(i64, 52))
        return builder.bitcast(bits, ir.DoubleType())

    return types.float64(sh), codegen


LN2_HI = 6.93147180369123816490e-01  # fdlibm's split of ln 2: k * LN2_HI exact for |k| < 2^11
LN2_LO = 1.90821492927058770002e-10
INV_LN2 = 1.44269504088896338700e+00


@intrinsic
def _fma(typingctx, a, b, c):
    """a * b + c rounded once (``llvm.fma.f64``, a vfmadd; vectorizes). Only in
    :func:`_tanh_poly` (the fast tiles); the exact tiles' arithmetic stays unfused."""
    if not all(isinstance(t, types.Float) for t in (a, b, c)):
        return None

    def codegen(context, builder, sig, args):
        v = [context.cast(builder, x, t, types.float64) for x, t in zip(args, sig.args)]
        fnty = ir.FunctionType(ir.DoubleType(), [ir.DoubleType()] * 3)
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.fma.f64")
        return builder.call(fn, v)

    return types.float64(a, b, c), codegen


# 1/(i+1)! for i = 0..12: expm1(r) = r * sum a_i r^i (Taylor, truncation < 5e-18 on |r| <= ln2/2)
_A0, _A1, _A2, _A3 = 1.0, 0.5, 1.6666666666666666e-01, 4.1666666666666664e-02
_A4, _A5, _A6 = 8.3333333333333332e-03, 1.3888888888888889e-03, 1.9841269841269841e-04
_A7, _A8, _A9 = 2.4801587301587302e-05, 2.7557319223985893e-06, 2.7557319223985888e-07
_A10, _A11, _A12 = 2.5052108385441720e-08, 2.0876756987868100e-09, 1.6059043836821613e-10


@njit(inline="always")
def _tanh_poly(x):
    """tanh(x) in straight-line arithmetic that vectorizes fully (no call): ``-m / (2 + m)``
    with ``m = expm1(-2|x|)``; ``expm1`` by Cody-Waite reduction (fdlibm's split of ln 2), a
    degree-13 Taylor series on |r| <= ln2/2 in Estrin's scheme with fused multiply-adds (its
    latency is what the substep waits on: 5 levels instead of 13 multiply-add pairs), and
    ``(2^k - 1) + 2^k q`` so that small |x| keep full relative accuracy. Within 4 ulps of
    libm's ``tanh`` (tests/sweep/test_lanes.py); |x| >= 20 gives +-1 exactly as libm does,
    NaN gives NaN."""
    ax = abs(x)
    y = -2.0 * (20.0 if 20.0 < ax else ax)  # tanh(20) is 1.0 in double; NaN stays NaN
    yc = y if y == y else 0.0  # NaN: the exponent from a number (r stays NaN)
    # k = round(y / ln 2) by the 1.5 * 2^52 shift (two adds, no conversion on the critical
    # path: strict IEEE arithmetic keeps them as written); 2^k from the shifted value's bits
    sh = yc * INV_LN2 + _SHIFT
    kf = sh - _SHIFT
    r = _fma(-kf, LN2_LO, _fma(-kf, LN2_HI, y))
    r2 = r * r
    r4 = r2 * r2
    r8 = r4 * r4
    q0 = _fma(_fma(_A3, r, _A2), r2, _fma(_A1, r, _A0))
    q1 = _fma(_fma(_A7, r, _A6), r2, _fma(_A5, r, _A4))
    q2 = _fma(_fma(_A11, r, _A10), r2, _fma(_A9, r, _A8))
    p = _fma(_fma(_A12, r4, q2), r8, _fma(q1, r4, q0))
    sc = _pow2_shifted(sh)
    m = _fma(sc, r * p, sc - 1.0)
    t = abs(m) / (2.0 + m)  # m <= 0; abs: +0.0 at x = 0
    return math.copysign(t, x)  # llvm.copysign: tanh(-0.0) is -0.0


@njit(inline="always")
def _exp_8(z):
    """exp(z) by its degree-8 Taylor series: truncation below 7e-20 for |z| <= 2^-5."""
    return 1.0 + z * (1.0 + z * (0.5 + z * (0.16666666666666666 + z * (
        0.041666666666666664 + z * (0.008333333333333333 + z * (0.001388888888888889 + z * (
            0.0001984126984126984 + z * 2.48015873015873e-05)))))))


@njit(inline="always")
def _fmin(a, b):
    """min(a, b) exactly as numba's builtin computes it (``b if b < a else a``), written out:
    the builtin is a call to a separately compiled overload, and those calls are what stopped
    the loop vectorizer on the substep loop ("call instruction cannot be vectorized")."""
    return b if b < a else a


@njit(inline="always")
def _fmax(a, b):
    """max(a, b) as numba's builtin: ``b if b > a else a`` (see :func:`_fmin`)."""
    return b if b > a else a


@njit(inline="always")
def _stage(soc, vts, vtl, im, omega, s0, voc0, dvoc, rs0, drs, ats0, dats, bts0, dbts, atl0,
           datl, btl0, dbtl, i_ref, i_lo, i_hi, fbm, K, j, sin_a, cos_a, acc, exact,
           settled):
    """model.dynamics_at for one lane (torque mode): the derivatives of the 12 tile states.
    ``acc`` = (g_ts, g_tl, cv_ts, cv_tl): the loss and capacitance-variation coefficients.
    ``exact`` (a constant where inlined): libm's ``tanh(v / v_eps)``, else
    :func:`_tanh_poly` of ``v * (1 / v_eps)``. ``settled`` (a constant: the fast
    quasi-static copy): ``im`` is I_ref, so I' = 0 and ``L_a I'`` are left out instead of
    computed as ``(I_ref - I_ref) / tau_c`` (0 wherever I_ref is finite; what changes is
    how the fused multiply-adds round, 1e-16 relative on a cycle's outputs).
    (At most 30 arguments: beyond that CPython passes them as a tuple, which numba's
    inliner does not take.)"""
    gts, gtl, cvts, cvtl = acc
    k = K[K_K, j]
    ra = K[K_RA, j]
    la = K[K_LA, j]
    ca = K[K_CA, j]
    cb = K[K_CB, j]
    cc = K[K_CC, j]
    inv_tau = K[K_INVTAU, j]
    dsoc_k = K[K_DSOC, j]
    r_g = K[K_RG, j]
    mass = K[K_MASS, j]
    g = K[K_G, j]
    crr = K[K_CRR, j]
    cda = K[K_CDA, j]
    rho = K[K_RHO, j]
    veps = K[K_VEPS, j]
    inv_veps = K[K_INVVEPS, j]
    road = K[K_ROAD, j] > 0.5
    inv_jeq = K[K_INVJEQ, j]
    s = _fmin(_fmax(soc, 0.0), 1.0)
    ds = s - s0
    voc = voc0 + dvoc * ds
    r_s = rs0 + drs * ds
    a_ts = ats0 + dats * ds
    b_ts = bts0 + dbts * ds
    a_tl = atl0 + datl * ds
    b_tl = btl0 + dbtl * ds
    e_th = voc - vts - vtl
    di_loop = (i_ref - im) * inv_tau
    di = 0.0 if settled else di_loop
    vm_loop = ra * im + la * di + k * omega
    vm = ra * im + k * omega if settled else vm_loop
    p_conv = ca + cb * abs(im) + cc * im * im
    p_pack = vm * im + p_conv
    # battery.pack_current_for_power as selects
    disc = e_th * e_th - 4.0 * r_s * p_pack
    # 2 p / (e_th + sqrt(disc)), or e_th / (2 r_s) (the maximum-power current) where
    # disc < 0: the arms' numerators and denominators selected first, one division
    neg = disc < 0.0
    num = e_th if neg else 2.0 * p_pack
    den = 2.0 * r_s if neg else e_th + math.sqrt(abs(disc))  # abs: lets LLVM vectorize sqrt
    ip = num / den
    ip = ip if e_th > 0.0 else 0.0
    ip = i_hi if ip > i_hi else (i_lo if ip < i_lo else ip)
    v_t = e_th - r_s * ip
    dsoc = ip * dsoc_k
    v = omega * r_g
    f_grav = mass * g * sin_a
    # the plant calls tanh only under ``road or fbm > 0``: computed always here and selected
    th = _tanh(v / veps) if exact else _tanh_poly(v * inv_veps)
    f_res_r = crr * mass * g * cos_a * th + 0.5 * rho * cda * v * abs(v)
    f_res = f_res_r if road else 0.0
    f_brake_b = fbm * th
    f_brake = f_brake_b if fbm > 0.0 else 0.0
    tau_load = (f_grav + f_res + f_brake) * r_g
    dvts = a_ts * ip - b_ts * vts
    dvtl = a_tl * ip - b_tl * vtl
    domega = (k * im - tau_load) * inv_jeq
    # the plant's E_BATT and E_CVAR rates: not carried, but the plant stops a step whose
    # increment of either is not finite (an RC voltage blowing up next to an empty battery).
    # The fast tiles leave them out (0): that happens at SOC ~0.005, where run_kernels redoes
    # the configuration with the exact tiles anyway (metrics.ill_conditioned)
    e_batt = r_s * ip * ip + vts * vts * gts + vtl * vtl * gtl if exact else 0.0
    e_cvar = dsoc * (cvts * vts * vts + cvtl * vtl * vtl) if exact else 0.0
    return (dsoc, dvts, dvtl, di, domega, v, v_t * ip, ra * im * im, p_conv, f_brake * v,
            f_res * v, voc * ip, e_batt, e_cvar)


@njit(inline="always")
def _i_in(im, h, di, settled):
    """The motor current ``im + h * di`` at a stage or the step's end, or ``im`` (I_ref,
    ``settled``: the fast quasi-static copy, where ``di`` is 0)."""
    i_next = im + h * di
    return im if settled else i_next


@njit(inline="always")
def _substep(T, K, E, M, j, hs, torque, blend, qs, sa1, ca1, sa2, ca2, sa4, ca4, exact):
    """One RK4 substep of lane ``j`` (rk4_substep with prepare), in place when the lane is
    alive and the increment finite; returns whether it was finite. ``exact``: the plant's
    divisions; else reciprocals (one division for the five of the cell, ``gear / radius``
    per configuration) and :func:`_stage`'s series tanh (docs/sweep.md, tolerance)."""
    ns = K[K_NS, j]
    limits = K[K_LIM, j] > 0.5
    soc = T[T_SOC, j]
    vts = T[T_VTS, j]
    vtl = T[T_VTL, j]
    omega = T[T_OMEGA, j]
    s = _fmin(_fmax(soc, 0.0), 1.0)
    # battery.cell_params_cached (the refresh pass made d = 0 where it re-evaluated)
    d = s - E[E_REF, j]
    # (fast: the cache reaches 4x as far, FAST_CACHE_REACH; R_tl's series then has degree 8)
    e_voc = E[E_VOC, j] * _exp_small(-35.0 * d)
    e_rs = E[E_RS, j] * _exp_small(-24.37 * d)
    e_rts = E[E_RTS, j] * _exp_small(-29.14 * d)
    e_cts = E[E_CTS, j] * _exp_small(-13.51 * d)
    e_rtl = E[E_RTL, j] * (_exp_small(-155.2 * d) if exact else _exp_8(-155.2 * d))
    e_ctl = E[E_CTL, j] * _exp_small(-27.12 * d)
    # s**2 and s**3 as numba computes them (int_power: s*s and s*(s*s)) but without its
    # loop, which would be a loop inside the lane loop and stop vectorization
    s2 = s * s
    s3 = s * s2
    voc = -1.031 * e_voc + 3.685 + 0.2156 * s - 0.1178 * s2 + 0.3201 * s3
    dvoc = 35.0 * 1.031 * e_voc + 0.2156 - 2.0 * 0.1178 * s + 3.0 * 0.3201 * s2
    rs = 0.1562 * e_rs + 0.07446
    drs = -24.37 * 0.1562 * e_rs
    rts = 0.3208 * e_rts + 0.04669
    drts = -29.14 * 0.3208 * e_rts
    cts = -752.9 * e_cts + 703.6
    dcts = 13.51 * 752.9 * e_cts
    rtl = 6.603 * e_rtl + 0.04984
    drtl = -155.2 * 6.603 * e_rtl
    ctl = -6056.0 * e_ctl + 4475.0
    dctl = 27.12 * 6056.0 * e_ctl
    # model._pack_coeffs
    sr = K[K_SR, j]  # ns / npar, as _pack_coeffs computes it
    inv_sr = K[K_INVSR, j]
    # the five reciprocals 1/R_ts, 1/R_tl, 1/C_ts, 1/C_tl, 1/(sr R_s): the plant's five
    # divisions (exact), or one division of their product and eleven multiplications
    # (each within a few ulps; the product stays within 1e-3..1e8 on SOC in [0, 1])
    pa = rts * rtl
    pb = cts * ctl
    pc = pa * pb
    q = 1.0 / (pc * rs)
    qc = q * rs  # 1 / (R_ts R_tl C_ts C_tl)
    qa = qc * pb  # 1 / (R_ts R_tl)
    qb = qc * pa  # 1 / (C_ts C_tl)
    g_ts = 1.0 / rts if exact else qa * rtl
    g_tl = 1.0 / rtl if exact else qa * rts
    e_ts = 1.0 / cts if exact else qb * ctl
    e_tl = 1.0 / ctl if exact else qb * cts
    c_voc = ns * voc
    c_dvoc = ns * dvoc
    c_rs = sr * rs
    c_drs = sr * drs
    c_ats = sr * e_ts
    c_dats = -sr * dcts * (e_ts * e_ts)
    b = g_ts * e_ts
    c_bts = b
    c_dbts = -(drts * cts + rts * dcts) * (b * b)
    c_atl = sr * e_tl
    c_datl = -sr * dctl * (e_tl * e_tl)
    b = g_tl * e_tl
    c_btl = b
    c_dbtl = -(drtl * ctl + rtl * dctl) * (b * b)
    # prepare: the loss and capacitance-variation accounts' coefficients
    q_gts = inv_sr * g_ts
    q_gtl = inv_sr * g_tl
    q_cvts = 0.5 * dcts * inv_sr
    q_cvtl = 0.5 * dctl * inv_sr
    # 1. pack current window
    inv_rs = 1.0 / c_rs if exact else (q * pc) * inv_sr
    e_th = c_voc - vts - vtl
    i_hi = 0.5 * e_th * inv_rs
    i_lo = -math.inf
    # every load is unconditional: LLVM may not speculate a load from an array, so a load
    # under a condition (``x if c else K[...]``, ``c and K[...]``) stops vectorization
    soc_min = K[K_SOCMIN, j]
    soc_max = K[K_SOCMAX, j]
    rate_hi = K[K_RATE_HI, j]
    rate_lo = K[K_RATE_LO, j]
    i_hi = 0.0 if soc <= soc_min else i_hi
    i_lo = 0.0 if soc >= soc_max else i_lo
    v_i_hi = (e_th - ns * K[K_VCMIN, j]) * inv_rs
    v_i_lo = (e_th - ns * K[K_VCMAX, j]) * inv_rs
    # both arms of every select are computed first: an expression in an arm would be
    # computed under a branch, which the vectorizer does not take
    i_hi_l = _fmin(_fmin(i_hi, v_i_hi), rate_hi)
    i_lo_l = _fmax(_fmax(i_lo, v_i_lo), rate_lo)
    i_hi = i_hi_l if limits else i_hi
    i_lo = i_lo_l if limits else i_lo
    i_hi = _fmax(i_hi, 0.0)
    i_lo = _fmin(i_lo, 0.0)
    p_hi = (e_th - c_rs * i_hi) * i_hi
    p_lo = (e_th - c_rs * i_lo) * i_lo
    p_lo = -INF if i_lo < -BIG else p_lo
    pmax = K[K_PMAX, j]
    p_hi_l = _fmin(p_hi, pmax)
    p_lo_l = _fmax(p_lo, -pmax)
    p_hi = p_hi_l if limits else p_hi
    p_lo = p_lo_l if limits else p_lo
    # 2. converter.motor_current_window as selects
    k = K[K_K, j]
    ra = K[K_RA, j]
    ca = K[K_CA, j]
    cb = K[K_CB, j]
    cc = K[K_CC, j]
    kw = k * omega
    A = ra + cc
    B = kw + cb
    C = ca - p_hi
    sd = math.sqrt(abs(B * B - 4.0 * A * C))  # >= 0 where used: C < 0 < A
    # -2 C / (B + sd) where B >= 0, else (-B + sd) / (2 A): arms selected, one division
    pos = B >= 0.0
    num = -2.0 * C if pos else -B + sd
    den = B + sd if pos else 2.0 * A
    im_hi = num / den
    im_hi = 0.0 if C >= 0.0 else im_hi
    im_hi = INF if abs(p_hi) > BIG else im_hi
    B = kw - cb
    C = ca - p_lo
    dd = B * B - 4.0 * A * C
    im_lo = -2.0 * C / (B + math.sqrt(abs(dd)))
    im_lo = -INF if ((B <= 0.0) | (dd < 0.0)) else im_lo
    im_lo = -INF if p_lo < -BIG else im_lo
    # 3. current reference (torque mode)
    i_unsat = K[K_IUNSAT, j]  # torque / k, computed where the torque is set
    ipk = K[K_IPEAK, j]
    ppk = K[K_PPEAK, j]
    ipk_w = _fmin(ipk, ppk / (k * abs(omega)))
    ipk = ipk_w if omega != 0.0 else ipk
    m_hi_l = _fmin(im_hi, ipk)
    m_lo_l = _fmax(im_lo, -ipk)
    m_hi = m_hi_l if limits else im_hi
    m_lo = m_lo_l if limits else im_lo
    i_ref = m_hi if i_unsat > m_hi else (m_lo if i_unsat < m_lo else i_unsat)
    # 4. friction brake
    short_nm = torque - k * i_ref
    f_short = -short_nm * K[K_GEAR, j] / K[K_RADIUS, j] if exact else -short_nm * K[K_GR, j]
    fbm = _fmin(f_short, K[K_BRAKEMAX, j])
    fbm = fbm if ((blend > 0.5) & (short_nm < 0.0)) else 0.0

    im_x = T[T_IM, j]
    im = i_ref if qs else im_x
    # the fast quasi-static copy leaves the current loop out (``_stage``): I stays I_ref
    # through the substep instead of I_ref + h (I_ref - I_ref) / tau_c
    settled = qs and not exact
    q0 = T[T_POS, j]
    hh = 0.5 * hs
    acc = (q_gts, q_gtl, q_cvts, q_cvtl)
    (a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11, a12, a13,
     a14) = _stage(
        soc, vts, vtl, im, omega, s, c_voc, c_dvoc, c_rs, c_drs, c_ats, c_dats, c_bts,
        c_dbts, c_atl, c_datl, c_btl, c_dbtl, i_ref, i_lo, i_hi, fbm, K, j, sa1, ca1, acc,
        exact, settled)
    (b1, b2, b3, b4, b5, b6, b7, b8, b9, b10, b11, b12, b13,
     b14) = _stage(
        soc + hh * a1, vts + hh * a2, vtl + hh * a3, _i_in(im, hh, a4, settled), omega + hh * a5,
        s, c_voc,
        c_dvoc, c_rs, c_drs, c_ats, c_dats, c_bts, c_dbts, c_atl, c_datl, c_btl, c_dbtl,
        i_ref, i_lo, i_hi, fbm, K, j, sa2, ca2, acc, exact, settled)
    (c1, c2, c3, c4, c5, c6, c7, c8, c9, c10, c11, c12, c13,
     c14) = _stage(
        soc + hh * b1, vts + hh * b2, vtl + hh * b3, _i_in(im, hh, b4, settled), omega + hh * b5,
        s, c_voc,
        c_dvoc, c_rs, c_drs, c_ats, c_dats, c_bts, c_dbts, c_atl, c_datl, c_btl, c_dbtl,
        i_ref, i_lo, i_hi, fbm, K, j, sa2, ca2, acc, exact, settled)
    (d1, d2, d3, d4, d5, d6, d7, d8, d9, d10, d11, d12, d13,
     d14) = _stage(
        soc + hs * c1, vts + hs * c2, vtl + hs * c3, _i_in(im, hs, c4, settled), omega + hs * c5,
        s, c_voc,
        c_dvoc, c_rs, c_drs, c_ats, c_dats, c_bts, c_dbts, c_atl, c_datl, c_btl, c_dbtl,
        i_ref, i_lo, i_hi, fbm, K, j, sa4, ca4, acc, exact, settled)
    n1 = a1 + 2.0 * b1 + 2.0 * c1 + d1
    n2 = a2 + 2.0 * b2 + 2.0 * c2 + d2
    n3 = a3 + 2.0 * b3 + 2.0 * c3 + d3
    n4 = a4 + 2.0 * b4 + 2.0 * c4 + d4
    n5 = a5 + 2.0 * b5 + 2.0 * c5 + d5
    n6 = a6 + 2.0 * b6 + 2.0 * c6 + d6
    n7 = a7 + 2.0 * b7 + 2.0 * c7 + d7
    n8 = a8 + 2.0 * b8 + 2.0 * c8 + d8
    n9 = a9 + 2.0 * b9 + 2.0 * c9 + d9
    n10 = a10 + 2.0 * b10 + 2.0 * c10 + d10
    n11 = a11 + 2.0 * b11 + 2.0 * c11 + d11
    n12 = a12 + 2.0 * b12 + 2.0 * c12 + d12
    n13 = a13 + 2.0 * b13 + 2.0 * c13 + d13
    n14 = a14 + 2.0 * b14 + 2.0 * c14 + d14
    # x * 0 is 0 for finite x, NaN otherwise (math.isfinite becomes llvm.is.fpclass,
    # which does not vectorize). The fast copies test the sum (14 operations instead of
    # 27): it is not finite where any term is not, and otherwise only if it overflows,
    # which no finite state comes near (and a run that ends early is redone exactly)
    z_each = (n1 * 0.0 + n2 * 0.0 + n3 * 0.0 + n4 * 0.0 + n5 * 0.0 + n6 * 0.0 + n7 * 0.0
              + n8 * 0.0 + n9 * 0.0 + n10 * 0.0 + n11 * 0.0 + n12 * 0.0 + n13 * 0.0
              + n14 * 0.0)
    z_sum = (n1 + n2 + n3 + n4 + n5 + n6 + n7 + n8 + n9 + n10 + n11 + n12 + n13 + n14) * 0.0
    z = z_each if exact else z_sum
    finite = z == 0.0
    alive = M[M_ALIVE, j] > 0.5
    go = finite & alive
    h6 = hs / 6.0
    ep = T[T_EPACK, j]
    ecu = T[T_ECU, j]
    ecv = T[T_ECONV, j]
    ebr = T[T_EBRAKE, j]
    ers = T[T_ERES, j]
    ech = T[T_ECHEM, j]
    nw = soc + h6 * n1
    T[T_SOC, j] = nw if go else soc
    nw = vts + h6 * n2
    T[T_VTS, j] = nw if go else vts
    nw = vtl + h6 * n3
    T[T_VTL, j] = nw if go else vtl
    nw = _i_in(im, h6, n4, settled)
    T[T_IM, j] = nw if go else im
    nw = omega + h6 * n5
    T[T_OMEGA, j] = nw if go else omega
    nw = q0 + h6 * n6
    T[T_POS, j] = nw if go else q0
    nw = ep + h6 * n7
    T[T_EPACK, j] = nw if go else ep
    nw = ecu + h6 * n8
    T[T_ECU, j] = nw if go else ecu
    nw = ecv + h6 * n9
    T[T_ECONV, j] = nw if go else ecv
    nw = ebr + h6 * n10
    T[T_EBRAKE, j] = nw if go else ebr
    nw = ers + h6 * n11
    T[T_ERES, j] = nw if go else ers
    nw = ech + h6 * n12
    T[T_ECHEM, j] = nw if go else ech
    return finite


@njit(inline="always")
def _shared_grade(ts, hs, gx, gy, cg, const_grade):
    """(sin, cos) of the grade at a substep's stage times ts, ts + hs/2, ts + hs: the
    terrain table by time (prepare's segment cache in ``cg``), or ``const_grade`` if finite."""
    if const_grade == const_grade:
        sa = math.sin(const_grade)
        ca = math.cos(const_grade)
        return sa, ca, sa, ca, sa, ca
    _grade_segment(ts, gx, gy, cg)
    a1, sa1 = grade_at(ts, gx, gy, cg)
    a2, sa2 = grade_at(ts + 0.5 * hs, gx, gy, cg)
    a4, sa4 = grade_at(ts + hs, gx, gy, cg)
    return sa1, math.cos(a1), sa2, math.cos(a2), sa4, math.cos(a4)


@njit
def _grade_table(nsteps, nsub, h, gx, gy, const_grade):
    """(sin, cos) of the grade at the three stage times of every substep of a run (row
    ``step * nsub + sub``), by :func:`_shared_grade` in the order a tile calls it: the same
    calls, so the same values, once for all tiles instead of once a tile (the libm sin and
    cos were 6-11% of a tile's time)."""
    SG = np.empty((nsteps * nsub, 6))
    cg = np.zeros(NC)
    hs = h / nsub
    for step in range(nsteps):
        t = step * h
        for sub in range(nsub):
            ts = t + sub * hs
            sa1, ca1, sa2, ca2, sa4, ca4 = _shared_grade(ts, hs, gx, gy, cg, const_grade)
            r = step * nsub + sub
            SG[r, 0] = sa1
            SG[r, 1] = ca1
            SG[r, 2] = sa2
            SG[r, 3] = ca2
            SG[r, 4] = sa4
            SG[r, 5] = ca4
    return SG


@njit
def _flat_table(nsub, h):
    """:func:`_grade_table` of one step on flat ground (the full-torque run): every row."""
    flat = np.zeros(1)
    return _grade_table(1, nsub, h, flat, flat, 0.0)


@njit(inline="always")
def _lane_substep(T, K, E, M, j, step, hs, qs, sa1, ca1, sa2, ca2, sa4, ca4, exact):
    """:func:`_substep` of lane ``j`` and its bookkeeping (a lane whose increment was not
    finite dies at ``step``). (Calling it for lanes ``j`` and ``j + W/2`` in one iteration,
    two dependency chains per vector iteration, measured no better than 8-wide vectors.)"""
    ok = _substep(T, K, E, M, j, hs, K[K_TORQUE, j], K[K_BLEND, j], qs, sa1, ca1,
                  sa2, ca2, sa4, ca4, exact)
    alive = M[M_ALIVE, j]
    done = M[M_DONE, j]
    dead = (not ok) & (alive > 0.5)
    M[M_DONE, j] = step if dead else done
    M[M_ALIVE, j] = 0.0 if dead else alive


@njit(inline="always")
def _step(T, K, E, M, B, R, step, h, nsub, qs, SG, base, nl, exact):
    """One plant step of the first ``nl`` lanes: ``nsub`` RK4 substeps (the grade's sin and cos from
    rows ``base + sub`` of :func:`_grade_table`), roll-back of lanes whose increment was not
    finite (``M_DONE`` = ``step``, lane dead), SOC clamp."""
    if nsub > 1:
        for r in range(NT):
            for j in range(W):
                B[r, j] = T[r, j]
    hs = h / nsub
    for sub in range(nsub):
        r = base + sub
        sa1, ca1, sa2, ca2, sa4, ca4 = SG[r, 0], SG[r, 1], SG[r, 2], SG[r, 3], SG[r, 4], SG[r, 5]
        _refresh_exps(T, E, R, exact)
        for j in range(nl):
            _lane_substep(T, K, E, M, j, step, hs, qs, sa1, ca1, sa2, ca2, sa4, ca4, exact)
    any_dead_now = False
    for j in range(W):
        any_dead_now |= M[M_DONE, j] == step and M[M_ALIVE, j] < 0.5
        s = T[T_SOC, j]
        T[T_SOC, j] = 0.0 if s < 0.0 else (1.0 if s > 1.0 else s)
    if nsub > 1 and any_dead_now:
        for j in range(W):
            if M[M_DONE, j] == step and M[M_ALIVE, j] < 0.5:
                for r in range(NT):
                    T[r, j] = B[r, j]


@njit(inline="always")
def _live_lanes(cnt, M, exact):
    """How many lanes a tile advances: all ``W`` (fast: a constant trip count, so which lane
    a configuration takes cannot change how LLVM contracts its arithmetic), or ``cnt``
    rounded up to ``VEC`` (exact: IEEE operations only, the same bits in a vector lane or
    in scalar code); the lanes past that are marked dead, so that a tile stops when its own
    configurations are done."""
    nl = VEC * ((cnt + VEC - 1) // VEC)
    nl = nl if exact else W
    for j in range(nl, W):
        M[M_ALIVE, j] = 0.0
    return nl


@njit(inline="always")
def _cycle_tile(lo, cnt, X0, P, G, BLEND, nsub, SG, ct, cv, h, nsteps, drv_every, qs, CY,
                exact):
    """batch.cycle_one for configurations lo..lo+cnt-1 advanced together (``exact``: a
    constant, see :func:`_cycle_tile_fast`)."""
    _prefer_512_bit()
    T = np.empty((NT, W))
    K = np.empty((NK, W))
    E = np.empty((NE, W))
    M = np.empty((NM, W))
    B = np.empty((NT, W))
    R = np.empty(W, np.int64)
    _load_tile(lo, cnt, X0, P, np.zeros(X0.shape[0]), BLEND, T, K, E, M)
    nl = _live_lanes(cnt, M, exact)
    for j in range(W):
        g = G[lo + min(j, cnt - 1)]
        M[M_KP, j] = g[D_KP]
        M[M_KI, j] = g[D_KI]
        M[M_KD, j] = g[D_KD]
        M[M_TMAX, j] = g[D_TMAX]
        M[M_KAW, j] = g[D_KAW]
        M[M_DT, j] = g[D_PERIOD]
        M[M_DONE, j] = nsteps
    soc0 = T[T_SOC].copy()
    pos0 = T[T_POS].copy()
    ep0 = T[T_EPACK].copy()
    ec0 = T[T_ECHEM].copy()
    for step in range(nsteps):
        t = step * h
        if step % drv_every == 0:
            v_des = interp(t, ct, cv)
            for j in range(W):  # sim.driver.driver_update, as selects
                alive = M[M_ALIVE, j] > 0.5
                v = T[T_OMEGA, j] * K[K_RG, j]
                err = abs(v_des - v)
                mx = M[M_MAXERR, j]
                M[M_MAXERR, j] = err if (alive & (err > mx)) else mx
                dt = M[M_DT, j]
                e = v_des - v
                deriv = -(v - M[M_PREV_V, j]) / dt
                deriv = deriv if M[M_HAVE_PREV, j] > 0.5 else 0.0
                M[M_PREV_V, j] = v
                M[M_HAVE_PREV, j] = 1.0
                u_unsat = M[M_KP, j] * e + M[M_INT, j] + M[M_KD, j] * deriv
                tmax = M[M_TMAX, j]
                u = _fmin(_fmax(u_unsat, -tmax), tmax)
                M[M_INT, j] += dt * (M[M_KI, j] * e + M[M_KAW, j] * (u - u_unsat))
                K[K_TORQUE, j] = u
                K[K_IUNSAT, j] = u / K[K_K, j]
        _step(T, K, E, M, B, R, step, h, nsub, qs, SG, step * nsub, nl, exact)
        if step % 64 == 63:
            n_alive = 0.0
            for j in range(W):
                n_alive += M[M_ALIVE, j]
            if n_alive == 0.0:
                break
    for j in range(cnt):
        cy = CY[lo + j]
        cy[CY_STEPS] = M[M_DONE, j]
        cy[CY_E_PACK] = T[T_EPACK, j] - ep0[j]
        cy[CY_E_CHEM] = T[T_ECHEM, j] - ec0[j]
        cy[CY_DIST] = T[T_POS, j] - pos0[j]
        cy[CY_SOC0] = soc0[j]
        cy[CY_SOC1] = T[T_SOC, j]
        cy[CY_MAX_ERR] = M[M_MAXERR, j]
        cy[CY_E_BRAKE] = T[T_EBRAKE, j]
        cy[CY_E_RES] = T[T_ERES, j]
        cy[CY_E_CU] = T[T_ECU, j]
        cy[CY_E_CONV] = T[T_ECONV, j]


@njit(inline="always")
def _accel_tile(lo, cnt, X0, P, TORQUE, nsub, SG, h, max_steps, qs, targets, TA, AC, exact):
    """batch.accel_one for configurations lo..lo+cnt-1 advanced together (flat, torque mode
    at ``TORQUE``, no brake blending); a lane stops once it reached the last target."""
    _prefer_512_bit()
    T = np.empty((NT, W))
    K = np.empty((NK, W))
    E = np.empty((NE, W))
    M = np.empty((NM, W))
    B = np.empty((NT, W))
    R = np.empty(W, np.int64)
    _load_tile(lo, cnt, X0, P, TORQUE, np.zeros(X0.shape[0]), T, K, E, M)
    nl = _live_lanes(cnt, M, exact)
    m = targets.shape[0]
    ta = np.full((m, W), np.nan)
    for j in range(W):
        M[M_DONE, j] = max_steps
        M[M_VPREV, j] = T[T_OMEGA, j] * K[K_RG, j]
    for step in range(max_steps):
        _step(T, K, E, M, B, R, step, h, nsub, qs, SG, 0, nl, exact)
        for k in range(m):
            tk = targets[k]
            for j in range(W):
                v = T[T_OMEGA, j] * K[K_RG, j]
                vp = M[M_VPREV, j]
                frac = (tk - vp) / (v - vp)
                frac = frac if v > vp else 1.0
                old = ta[k, j]
                hit = (M[M_ALIVE, j] > 0.5) & (v >= tk) & (old != old)
                new = (step + frac) * h
                ta[k, j] = new if hit else old
        n_alive = 0.0
        for j in range(W):
            alive = M[M_ALIVE, j] > 0.5
            last = ta[m - 1, j]
            fin = alive & (last == last)
            done = M[M_DONE, j]
            M[M_DONE, j] = step + 1 if fin else done
            a_new = 0.0 if fin else M[M_ALIVE, j]
            M[M_ALIVE, j] = a_new
            v = T[T_OMEGA, j] * K[K_RG, j]
            vp = M[M_VPREV, j]
            M[M_VPREV, j] = v if (alive & (not fin)) else vp
            n_alive += a_new
        if n_alive == 0.0:
            break
    for j in range(cnt):
        for k in range(m):
            TA[lo + j, k] = ta[k, j]
        AC[lo + j, AC_STEPS] = M[M_DONE, j]
        AC[lo + j, AC_V_END] = T[T_OMEGA, j] * K[K_RG, j]


# ---- one compiled copy per arithmetic and plant: ``exact`` and ``qs`` are constants in
# each, so LLVM folds the selects on them before it vectorizes (the flags cost nothing in
# the loop) and the fast quasi-static copy leaves the current loop out --------------------

@njit(fastmath={"contract"})
def _cycle_tile_fast_qs(lo, cnt, X0, P, G, BLEND, nsub, SG, ct, cv, h, nsteps, drv_every, CY):
    """:func:`_cycle_tile` of the quasi-static plant with reciprocals, the series tanh and
    fused multiply-adds (numba's ``fastmath={"contract"}``: ``a * b + c`` may round once;
    nothing reordered, no finite-math assumption, so the finiteness checks hold), the
    current loop left out (``_stage``'s ``settled``): within docs/sweep.md's tolerance of
    the plant."""
    _cycle_tile(lo, cnt, X0, P, G, BLEND, nsub, SG, ct, cv, h, nsteps, drv_every, True, CY,
                False)


@njit(fastmath={"contract"})
def _cycle_tile_fast_full(lo, cnt, X0, P, G, BLEND, nsub, SG, ct, cv, h, nsteps, drv_every,
                          CY):
    """:func:`_cycle_tile_fast_qs` for the full plant (the current loop integrated)."""
    _cycle_tile(lo, cnt, X0, P, G, BLEND, nsub, SG, ct, cv, h, nsteps, drv_every, False, CY,
                False)


@njit
def _cycle_tile_exact_qs(lo, cnt, X0, P, G, BLEND, nsub, SG, ct, cv, h, nsteps, drv_every,
                         CY):
    """:func:`_cycle_tile` of the quasi-static plant with the plant's arithmetic (bit for
    bit the rows)."""
    _cycle_tile(lo, cnt, X0, P, G, BLEND, nsub, SG, ct, cv, h, nsteps, drv_every, True, CY,
                True)


@njit
def _cycle_tile_exact_full(lo, cnt, X0, P, G, BLEND, nsub, SG, ct, cv, h, nsteps, drv_every,
                           CY):
    """:func:`_cycle_tile_exact_qs` for the full plant."""
    _cycle_tile(lo, cnt, X0, P, G, BLEND, nsub, SG, ct, cv, h, nsteps, drv_every, False, CY,
                True)


@njit(fastmath={"contract"})
def _accel_tile_fast_qs(lo, cnt, X0, P, TORQUE, nsub, SG, h, max_steps, targets, TA, AC):
    """:func:`_accel_tile` in :func:`_cycle_tile_fast_qs`'s arithmetic and plant."""
    _accel_tile(lo, cnt, X0, P, TORQUE, nsub, SG, h, max_steps, True, targets, TA, AC, False)


@njit(fastmath={"contract"})
def _accel_tile_fast_full(lo, cnt, X0, P, TORQUE, nsub, SG, h, max_steps, targets, TA, AC):
    """:func:`_accel_tile` in :func:`_cycle_tile_fast_full`'s arithmetic and plant."""
    _accel_tile(lo, cnt, X0, P, TORQUE, nsub, SG, h, max_steps, False, targets, TA, AC, False)


@njit
def _accel_tile_exact_qs(lo, cnt, X0, P, TORQUE, nsub, SG, h, max_steps, targets, TA, AC):
    """:func:`_accel_tile` of the quasi-static plant with the plant's arithmetic."""
    _accel_tile(lo, cnt, X0, P, TORQUE, nsub, SG, h, max_steps, True, targets, TA, AC, True)


@njit
def _accel_tile_exact_full(lo, cnt, X0, P, TORQUE, nsub, SG, h, max_steps, targets, TA, AC):
    """:func:`_accel_tile` of the full plant with the plant's arithmetic."""
    _accel_tile(lo, cnt, X0, P, TORQUE, nsub, SG, h, max_steps, False, targets, TA, AC, True)


# ---- drivers over tiles: prange (the CLI) or serial (a Dask task owns one core); the
# ``_exact`` ones bit for bit the rows. ``qs`` picks the plant's copy of the tile. Each
# loop is written once: ``prange`` is ``range`` in a function compiled without
# ``parallel=True``, and numba inlines the loop before it converts it to a parallel one ----

@njit(inline="always")
def _cycle_tiles_fast(X0, P, G, BLEND, nsub, gx, gy, ct, cv, h, nsteps, drv_every, qs, CY):
    """:func:`_cycle_tile_fast_qs` or ``_full`` over every tile of ``W`` rows of ``P``."""
    n = P.shape[0]
    SG = _grade_table(nsteps, nsub, h, gx, gy, np.nan)
    for b in prange((n + W - 1) // W):
        lo = b * W
        cnt = min(W, n - lo)
        if qs:
            _cycle_tile_fast_qs(lo, cnt, X0, P, G, BLEND, nsub, SG, ct, cv, h, nsteps, drv_every, CY)
        else:
            _cycle_tile_fast_full(lo, cnt, X0, P, G, BLEND, nsub, SG, ct, cv, h, nsteps, drv_every, CY)


@njit(inline="always")
def _cycle_tiles_exact(X0, P, G, BLEND, nsub, gx, gy, ct, cv, h, nsteps, drv_every, qs, CY,
                       width):
    """:func:`_cycle_tile_exact_qs` or ``_full`` over every tile of ``width`` rows."""
    n = P.shape[0]
    SG = _grade_table(nsteps, nsub, h, gx, gy, np.nan)
    for b in prange((n + width - 1) // width):
        lo = b * width
        cnt = min(width, n - lo)
        if qs:
            _cycle_tile_exact_qs(lo, cnt, X0, P, G, BLEND, nsub, SG, ct, cv, h, nsteps, drv_every, CY)
        else:
            _cycle_tile_exact_full(lo, cnt, X0, P, G, BLEND, nsub, SG, ct, cv, h, nsteps, drv_every, CY)


@njit(inline="always")
def _accel_tiles_fast(X0, P, TORQUE, nsub, h, max_steps, qs, targets, TA, AC):
    """:func:`_accel_tile_fast_qs` or ``_full`` over every tile of ``W`` rows of ``P``."""
    n = P.shape[0]
    SG = _flat_table(nsub, h)
    for b in prange((n + W - 1) // W):
        lo = b * W
        cnt = min(W, n - lo)
        if qs:
            _accel_tile_fast_qs(lo, cnt, X0, P, TORQUE, nsub, SG, h, max_steps, targets, TA, AC)
        else:
            _accel_tile_fast_full(lo, cnt, X0, P, TORQUE, nsub, SG, h, max_steps, targets, TA, AC)


@njit(inline="always")
def _accel_tiles_exact(X0, P, TORQUE, nsub, h, max_steps, qs, targets, TA, AC, width):
    """:func:`_accel_tile_exact_qs` or ``_full`` over every tile of ``width`` rows."""
    n = P.shape[0]
    SG = _flat_table(nsub, h)
    for b in prange((n + width - 1) // width):
        lo = b * width
        cnt = min(width, n - lo)
        if qs:
            _accel_tile_exact_qs(lo, cnt, X0, P, TORQUE, nsub, SG, h, max_steps, targets, TA, AC)
        else:
            _accel_tile_exact_full(lo, cnt, X0, P, TORQUE, nsub, SG, h, max_steps, targets, TA, AC)


@njit(parallel=True)
def cycle_parallel(X0, P, G, BLEND, nsub, gx, gy, ct, cv, h, nsteps, drv_every, qs, CY):
    """:func:`_cycle_tile` over every tile of the rows of ``P``; one ``nsub`` for all."""
    _cycle_tiles_fast(X0, P, G, BLEND, nsub, gx, gy, ct, cv, h, nsteps, drv_every, qs, CY)


@njit
def cycle_serial(X0, P, G, BLEND, nsub, gx, gy, ct, cv, h, nsteps, drv_every, qs, CY):
    _cycle_tiles_fast(X0, P, G, BLEND, nsub, gx, gy, ct, cv, h, nsteps, drv_every, qs, CY)


@njit(parallel=True)
def cycle_parallel_exact(X0, P, G, BLEND, nsub, gx, gy, ct, cv, h, nsteps, drv_every, qs, CY,
                         width):
    _cycle_tiles_exact(X0, P, G, BLEND, nsub, gx, gy, ct, cv, h, nsteps, drv_every, qs, CY,
                       width)


@njit
def cycle_serial_exact(X0, P, G, BLEND, nsub, gx, gy, ct, cv, h, nsteps, drv_every, qs, CY,
                       width):
    _cycle_tiles_exact(X0, P, G, BLEND, nsub, gx, gy, ct, cv, h, nsteps, drv_every, qs, CY,
                       width)


@njit(parallel=True)
def accel_parallel(X0, P, TORQUE, nsub, h, max_steps, qs, targets, TA, AC):
    """:func:`_accel_tile` over every tile of the rows of ``P``; one ``nsub`` for all."""
    _accel_tiles_fast(X0, P, TORQUE, nsub, h, max_steps, qs, targets, TA, AC)


@njit
def accel_serial(X0, P, TORQUE, nsub, h, max_steps, qs, targets, TA, AC):
    _accel_tiles_fast(X0, P, TORQUE, nsub, h, max_steps, qs, targets, TA, AC)


@njit(parallel=True)
def accel_parallel_exact(X0, P, TORQUE, nsub, h, max_steps, qs, targets, TA, AC, width):
    _accel_tiles_exact(X0, P, TORQUE, nsub, h, max_steps, qs, targets, TA, AC, width)


@njit
def accel_serial_exact(X0, P, TORQUE, nsub, h, max_steps, qs, targets, TA, AC, width):
    _accel_tiles_exact(X0, P, TORQUE, nsub, h, max_steps, qs, targets, TA, AC, width)
