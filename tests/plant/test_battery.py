"""Cell functions, pack scaling and the closed-form pack current.

Reference numbers: the SOC functions of model.md (Chen & Rincon-Mora 2006, eqs. 2-6),
evaluated here independently with numpy.
"""

import math

import numpy as np
import pytest

from bevhil.config import Config, with_overrides
from bevhil.plant import battery as b
from bevhil.plant import indices as ix
from bevhil.plant.model import NC, dynamics, prepare
from bevhil.plant.params import build_params, initial_state

SOCS = [0.0, 0.05, 0.1, 0.3, 0.5, 0.8, 0.98, 1.0]


def ref(soc):
    e = np.exp
    return {
        "voc": -1.031 * e(-35 * soc) + 3.685 + 0.2156 * soc - 0.1178 * soc**2 + 0.3201 * soc**3,
        "rs": 0.1562 * e(-24.37 * soc) + 0.07446,
        "rts": 0.3208 * e(-29.14 * soc) + 0.04669,
        "cts": -752.9 * e(-13.51 * soc) + 703.6,
        "rtl": 6.603 * e(-155.2 * soc) + 0.04984,
        "ctl": -6056 * e(-27.12 * soc) + 4475,
    }


@pytest.mark.parametrize("soc", SOCS)
def test_cell_functions_match_model_md(soc):
    r = ref(soc)
    assert b.cell_voc(soc) == pytest.approx(r["voc"], rel=1e-14)
    assert b.cell_rs(soc) == pytest.approx(r["rs"], rel=1e-14)
    assert b.cell_rts(soc) == pytest.approx(r["rts"], rel=1e-14)
    assert b.cell_cts(soc) == pytest.approx(r["cts"], rel=1e-14)
    assert b.cell_rtl(soc) == pytest.approx(r["rtl"], rel=1e-14)
    assert b.cell_ctl(soc) == pytest.approx(r["ctl"], rel=1e-14)


def test_cell_function_spot_values_by_hand():
    # V_oc(1) = 3.685 + 0.2156 - 0.1178 + 0.3201 (exp term ~6e-16); V_oc(0) = 3.685 - 1.031
    assert b.cell_voc(1.0) == pytest.approx(4.1029, abs=1e-12)
    assert b.cell_voc(0.0) == pytest.approx(2.654, abs=1e-12)
    assert b.cell_rs(0.0) == pytest.approx(0.23066, abs=1e-12)
    assert b.cell_ctl(0.0) == pytest.approx(-1581.0, abs=1e-9)  # negative below SOC ~1.2 %


@pytest.mark.parametrize("soc", [0.2, 0.5, 0.8])
def test_taylor_derivatives_match_finite_differences(soc):
    out = np.zeros(12)
    b.cell_params_taylor(soc, out, 0)
    fns = [b.cell_voc, b.cell_rs, b.cell_rts, b.cell_cts, b.cell_rtl, b.cell_ctl]
    for i, f in enumerate(fns):
        assert out[2 * i] == pytest.approx(f(soc), rel=1e-14)
        d = (f(soc + 1e-4) - f(soc - 1e-4)) / 2e-4
        assert out[2 * i + 1] == pytest.approx(d, rel=1e-5, abs=1e-7)


def _outputs(cfg, x, u):
    p = build_params(cfg)
    c = np.zeros(NC)
    dx = np.zeros(ix.NX)
    y = np.zeros(ix.NY)
    gx, gy = np.array([0.0, 1.0]), np.zeros(2)
    prepare(0.0, x, u, p, gx, gy, c)
    dynamics(0.0, x, c, p, gx, gy, dx, y, True, True)
    return p, dx, y


def test_pack_scaling_paper_section_2_1():
    """74S x 8P: V_oc x N_s; resistors x N_s/N_p; capacitors x N_p/N_s; I_cell = I_p/N_p."""
    cfg = Config()
    soc = 0.8
    x = initial_state(cfg, soc)
    x[ix.X_VTS] = 1.0
    x[ix.X_VTL] = 2.0
    u = np.zeros(ix.NU)
    u[ix.U_MODE] = ix.MODE_PACK_CURRENT
    u[ix.U_GRADE] = math.nan
    ip = 50.0
    u[ix.U_PACK_CURRENT] = ip
    p, dx, y = _outputs(cfg, x, u)
    r = ref(soc)
    ns, npar = 74, 8
    assert y[ix.Y_VOC] == pytest.approx(ns * r["voc"], rel=1e-13)
    v_expected = ns * r["voc"] - ip * r["rs"] * ns / npar - 1.0 - 2.0
    assert y[ix.Y_PACK_V] == pytest.approx(v_expected, rel=1e-13)
    assert y[ix.Y_PACK_I] == ip
    # dSOC/dt = -I_cell / C_cap, I_cell = I_p / N_p, C_cap = 3600 * 0.85 As
    assert dx[ix.X_SOC] == pytest.approx(-(ip / npar) / (3600 * 0.85), rel=1e-13)
    # dV_ts/dt = I/C - V/(RC) with pack R x Ns/Np and C x Np/Ns
    c_ts = r["cts"] * npar / ns
    r_ts = r["rts"] * ns / npar
    assert dx[ix.X_VTS] == pytest.approx(ip / c_ts - 1.0 / (r_ts * c_ts), rel=1e-12)
    c_tl = r["ctl"] * npar / ns
    r_tl = r["rtl"] * ns / npar
    assert dx[ix.X_VTL] == pytest.approx(ip / c_tl - 2.0 / (r_tl * c_tl), rel=1e-12)
    # the paper's "244.2 V" is 74 x 3.3 V nominal
    assert 74 * 3.3 == pytest.approx(244.2)


@pytest.mark.parametrize("p_w", [-20e3, -1.0, 0.0, 1.0, 5e3, 25e3])
def test_pack_current_closed_form_solves_power_balance(p_w):
    e, r = 290.0, 0.7
    i, ok = b.pack_current_for_power(e, r, p_w)
    assert ok
    assert (e - r * i) * i == pytest.approx(p_w, abs=1e-9)
    assert abs(i) < e / (2 * r)  # the root nearest zero


def test_pack_current_beyond_max_power_is_limited_and_flagged():
    e, r = 290.0, 0.7
    i, ok = b.pack_current_for_power(e, r, e * e / (4 * r) * 1.01)
    assert not ok
    assert i == pytest.approx(e / (2 * r))
    i, ok = b.pack_current_for_power(-1.0, r, 100.0)
    assert not ok and i == 0.0 and math.isfinite(i)


def test_soc_guards_stop_discharge_at_zero_and_charge_at_one():
    cfg = Config()
    u = np.zeros(ix.NU)
    u[ix.U_MODE] = ix.MODE_PACK_CURRENT
    u[ix.U_GRADE] = math.nan
    u[ix.U_PACK_CURRENT] = 10.0
    _, dx, y = _outputs(cfg, initial_state(cfg, 0.0), u)
    assert y[ix.Y_PACK_I] == 0.0 and dx[ix.X_SOC] == 0.0
    assert int(y[ix.Y_FLAGS]) & ix.FLAG_SOC_LOW
    u[ix.U_PACK_CURRENT] = -10.0
    _, dx, y = _outputs(cfg, initial_state(cfg, 1.0), u)
    assert y[ix.Y_PACK_I] == 0.0 and dx[ix.X_SOC] == 0.0
    assert int(y[ix.Y_FLAGS]) & ix.FLAG_SOC_HIGH


def test_cell_voltage_limits_give_limited_flagged_current():
    cfg = with_overrides(Config(), limits={"enabled": True})
    u = np.zeros(ix.NU)
    u[ix.U_MODE] = ix.MODE_PACK_CURRENT
    u[ix.U_GRADE] = math.nan
    u[ix.U_PACK_CURRENT] = 1000.0  # far beyond what the cells take at 3.0 V
    _, _, y = _outputs(cfg, initial_state(cfg, 0.3), u)
    assert y[ix.Y_PACK_I] <= cfg.battery.max_discharge_current_a
    assert y[ix.Y_VCELL] >= cfg.battery.cell_voltage_min_v - 1e-9
    assert int(y[ix.Y_FLAGS]) & (ix.FLAG_VCELL_LOW | ix.FLAG_PACK_I_LIMIT)
    assert np.all(np.isfinite(y))
