"""Chen & Rincon-Mora Li-ion cell (TCL PL-383562) scaled to an N_s x N_p pack.

Cell functions are model.md "SOC functions" (Chen & Rincon-Mora 2006, eqs. 2-6) with SOC in
0..1 and results in V, ohm, F. Pack scaling is Seaman & McPhee 2010, sec. 2.1: open-circuit
voltage x N_s, resistors x N_s/N_p, capacitors x N_p/N_s, capacity-circuit current I_p/N_p.
"""

from __future__ import annotations

import math

from bevhil._jit import njit


@njit
def cell_voc(soc):
    """Open-circuit voltage, V."""
    return -1.031 * math.exp(-35.0 * soc) + 3.685 + 0.2156 * soc - 0.1178 * soc**2 + 0.3201 * soc**3


@njit
def cell_rs(soc):
    """Series resistance R_s, ohm."""
    return 0.1562 * math.exp(-24.37 * soc) + 0.07446


@njit
def cell_rts(soc):
    """Short transient resistance R_ts, ohm."""
    return 0.3208 * math.exp(-29.14 * soc) + 0.04669


@njit
def cell_cts(soc):
    """Short transient capacitance C_ts, F."""
    return -752.9 * math.exp(-13.51 * soc) + 703.6


@njit
def cell_rtl(soc):
    """Long transient resistance R_tl, ohm."""
    return 6.603 * math.exp(-155.2 * soc) + 0.04984


@njit
def cell_ctl(soc):
    """Long transient capacitance C_tl, F."""
    return -6056.0 * math.exp(-27.12 * soc) + 4475.0


@njit
def pack_current_for_power(e_v, r_ohm, p_w):
    """Pack current for a terminal power demand, closed form (model.md, Power controller).

    Solves ``(E - R*I)*I = P`` for the root nearest zero, in the cancellation-free form
    ``I = 2P / (E + sqrt(E^2 - 4RP))``; E is the pack's Thevenin source voltage (V), R its
    series resistance (ohm), P the power out of the terminals (W, negative = charging).
    Returns ``(I, feasible)``: when ``P > E^2/(4R)`` the pack cannot deliver it and the
    current at maximum power, ``E/(2R)``, is returned with ``feasible = False``.
    """
    if not (e_v > 0.0):
        return 0.0, False
    disc = e_v * e_v - 4.0 * r_ohm * p_w
    if disc < 0.0:
        return e_v / (2.0 * r_ohm), False
    return 2.0 * p_w / (e_v + math.sqrt(disc)), True


@njit(inline="always")
def _cell_from_exps(soc, e_voc, e_rs, e_rts, e_cts, e_rtl, e_ctl, out, o):
    """The six cell functions and d/dSOC from their exponential terms (model.md)."""
    out[o + 0] = -1.031 * e_voc + 3.685 + 0.2156 * soc - 0.1178 * soc**2 + 0.3201 * soc**3
    out[o + 1] = 35.0 * 1.031 * e_voc + 0.2156 - 2.0 * 0.1178 * soc + 3.0 * 0.3201 * soc**2
    out[o + 2] = 0.1562 * e_rs + 0.07446
    out[o + 3] = -24.37 * 0.1562 * e_rs
    out[o + 4] = 0.3208 * e_rts + 0.04669
    out[o + 5] = -29.14 * 0.3208 * e_rts
    out[o + 6] = -752.9 * e_cts + 703.6
    out[o + 7] = 13.51 * 752.9 * e_cts
    out[o + 8] = 6.603 * e_rtl + 0.04984
    out[o + 9] = -155.2 * 6.603 * e_rtl
    out[o + 10] = -6056.0 * e_ctl + 4475.0
    out[o + 11] = 27.12 * 6056.0 * e_ctl


@njit(inline="always")
def _cell_exps(soc):
    """The six exponential terms of the cell functions at ``soc``, in layout order."""
    # above SOC 0.3 the R_tl exponential is below 1e-20 (under an ulp of 0.04984): skipped
    e_rtl = math.exp(-155.2 * soc) if soc < 0.3 else 0.0
    return (math.exp(-35.0 * soc), math.exp(-24.37 * soc), math.exp(-29.14 * soc),
            math.exp(-13.51 * soc), e_rtl, math.exp(-27.12 * soc))


@njit
def cell_params_taylor(soc, out, o):
    """The six cell functions and their SOC derivatives at ``soc``, into ``out[o:o+12]``.

    Layout: (V_oc, dV_oc), (R_s, dR_s), (R_ts, dR_ts), (C_ts, dC_ts), (R_tl, dR_tl),
    (C_tl, dC_tl); units V, ohm, F and per unit SOC.
    """
    e_voc, e_rs, e_rts, e_cts, e_rtl, e_ctl = _cell_exps(soc)
    _cell_from_exps(soc, e_voc, e_rs, e_rts, e_cts, e_rtl, e_ctl, out, o)


# ---- the same from exponentials carried between calls ----
EXP_CACHE_N = 8  # cache layout: [valid (1.0), SOC_ref, the six exp(-rate * SOC_ref)]
# the largest rate is 155.2: within this SOC of the reference |rate * dSOC| <= 2^-7
EXP_CACHE_REACH = 2.0**-7 / 155.2


@njit(inline="always")
def _exp_small(z):
    """exp(z) for |z| <= 2^-7 to rounding: degree-6 Taylor series (truncation < 4e-19)."""
    return 1.0 + z * (1.0 + z * (0.5 + z * (0.16666666666666666 + z * (
        0.041666666666666664 + z * (0.008333333333333333 + z * 0.001388888888888889)))))


@njit
def cell_params_cached(soc, out, o, cache, k):
    """:func:`cell_params_taylor` with the exponentials carried in ``cache[k:k+8]``.

    Within ``EXP_CACHE_REACH`` (5.0e-5) of the SOC they were last evaluated at, each is
    ``exp(-a s_ref) * exp(-a (s - s_ref))`` with the second factor a short series: the
    same values to an ulp or two for a fraction of the cost of six ``exp`` calls (the
    offline loop moves SOC by ~1e-6 a step, so it re-evaluates every few dozen steps). A
    zeroed cache is empty; any SOC jump re-evaluates.
    """
    d = soc - cache[k + 1]
    if cache[k] == 1.0 and abs(d) <= EXP_CACHE_REACH:
        _cell_from_exps(soc, cache[k + 2] * _exp_small(-35.0 * d),
                        cache[k + 3] * _exp_small(-24.37 * d),
                        cache[k + 4] * _exp_small(-29.14 * d),
                        cache[k + 5] * _exp_small(-13.51 * d),
                        cache[k + 6] * _exp_small(-155.2 * d),
                        cache[k + 7] * _exp_small(-27.12 * d), out, o)
        return
    e_voc, e_rs, e_rts, e_cts, e_rtl, e_ctl = _cell_exps(soc)
    cache[k] = 1.0 if soc == soc else 0.0  # NaN: nothing cached
    cache[k + 1] = soc
    cache[k + 2] = e_voc
    cache[k + 3] = e_rs
    cache[k + 4] = e_rts
    cache[k + 5] = e_cts
    cache[k + 6] = e_rtl
    cache[k + 7] = e_ctl
    _cell_from_exps(soc, e_voc, e_rs, e_rts, e_cts, e_rtl, e_ctl, out, o)
