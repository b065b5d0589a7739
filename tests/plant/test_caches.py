"""What prepare carries from one step to the next in ``c``: the cell exponentials and the
terrain segment. Either must give what a fresh evaluation gives, whatever the sequence."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bevhil.config import Config
from bevhil.plant import battery as b
from bevhil.plant import indices as ix
from bevhil.plant.model import C_EXP, C_G_A0, C_G_HI, C_G_LO, C_G_SIN, C_G_SLOPE, NC, forget_terrain, prepare
from bevhil.plant.params import build_params, initial_state
from bevhil.sim.plant import Plant
from bevhil.sim.scenarios import get_scenario

ULP = np.finfo(float).eps


def _fresh(soc):
    out = np.zeros(12)
    b.cell_params_taylor(soc, out, 0)
    return out


def test_cached_exponentials_equal_fresh_ones_over_a_discharge():
    """SOC falling by ~1e-6 a step (the offline rate) from 0.9 to 0.02, then jumps: every
    value agrees with a fresh evaluation to the conditioning of exp itself (rounding the
    argument a*SOC costs up to a*SOC ulp, 46 ulp for R_tl's 155.2 at SOC 0.3) plus a few
    ulp; below 1e-17 absolute where fresh evaluation drops R_tl's exponential (SOC >= 0.3)."""
    cache = np.zeros(b.EXP_CACHE_N)
    out = np.zeros(12)
    socs = np.concatenate([np.linspace(0.9, 0.02, 220_001),  # 4e-6 apart
                           [0.02, 0.7, 0.7 - 3e-5, 1.0, 0.0, 0.30001, 0.29998]])
    reused = 0
    for s in socs:
        ref_before = cache[1]
        b.cell_params_cached(s, out, 0, cache, 0)
        reused += cache[1] == ref_before
        ref = _fresh(s)
        tol = (8.0 + 155.2 * s) * ULP * np.abs(ref) + 1e-17
        assert np.all(np.abs(out - ref) <= tol), (s, np.abs(out - ref) / np.abs(ref))
    assert reused > 0.9 * len(socs)  # the series, not exp, served almost every call


def test_exponential_cache_reuses_within_reach_and_refreshes_beyond():
    cache = np.zeros(b.EXP_CACHE_N)
    out = np.zeros(12)
    b.cell_params_cached(0.5, out, 0, cache, 0)
    assert cache[0] == 1.0 and cache[1] == 0.5  # a zeroed cache is empty: evaluated
    b.cell_params_cached(0.5 - 0.9 * b.EXP_CACHE_REACH, out, 0, cache, 0)
    assert cache[1] == 0.5  # within reach: the series
    b.cell_params_cached(0.5 - 1.1 * b.EXP_CACHE_REACH, out, 0, cache, 0)
    assert cache[1] == 0.5 - 1.1 * b.EXP_CACHE_REACH  # beyond: evaluated again
    b.cell_params_cached(math.nan, out, 0, cache, 0)
    assert np.isnan(out[0]) and cache[0] == 0.0  # NaN propagates and caches nothing
    b.cell_params_cached(0.4, out, 0, cache, 0)
    np.testing.assert_array_equal(out, _fresh(0.4))


def test_series_is_exact_to_rounding_at_the_edge_of_its_reach():
    z = np.linspace(-2.0**-7, 2.0**-7, 1001)
    approx = np.array([b._exp_small(v) for v in z])
    assert np.max(np.abs(approx - np.exp(z)) / np.exp(z)) <= 2 * ULP


def _grade_ref(q, gx, gy):
    """An independent lookup of the segment holding q (half-open [lo, hi))."""
    n = len(gx)
    if n == 1 or q < gx[0]:
        return gy[0], 0.0
    if q >= gx[-1]:
        return gy[-1], 0.0
    lo = int(np.searchsorted(gx, q, side="right")) - 1
    return gy[lo], (gy[lo + 1] - gy[lo]) / (gx[lo + 1] - gx[lo])


@pytest.mark.parametrize("by_distance", [False, True])
def test_cached_terrain_segment_matches_a_fresh_lookup(by_distance):
    """Random walks forwards and backwards over a table with steps and ramps, with the
    segment cached in c from one call to the next: the cache equals a fresh lookup."""
    cfg = Config()
    p = build_params(cfg, grade_by_distance=by_distance)
    gx = np.array([0.0, 5.0, 5.0, 9.5, 12.0, 20.0, 20.0, 30.0])
    gy = np.array([0.0, 0.0, 0.1, 0.1, -0.05, 0.02, 0.0, 0.03])
    x = initial_state(cfg)
    u = np.zeros(ix.NU)
    u[ix.U_GRADE] = math.nan
    c = np.zeros(NC)
    rng = np.random.default_rng(7)
    q = -1.0
    for _ in range(4000):
        q += rng.choice([1e-3, 0.5, -0.3, 5.0, -7.0, 0.0])
        if rng.random() < 0.05:
            q = float(rng.choice(gx))  # exactly on a breakpoint
        x[ix.X_POS] = q
        prepare(0.0 if by_distance else q, x, u, p, gx, gy, c)
        a0, slope = _grade_ref(q, gx, gy)
        assert c[C_G_LO] <= q < c[C_G_HI], q
        assert (c[C_G_A0], c[C_G_SLOPE]) == (a0, pytest.approx(slope, rel=1e-15)), q
        assert c[C_G_SIN] == math.sin(a0)


def test_plant_forgets_the_cached_segment_when_its_table_moves():
    """start_terrain_clock shifts the time table in place; reset puts it back."""
    cfg = Config()
    pl = Plant(cfg, 1e-3, terrain=get_scenario("hill-up"))
    for _ in range(200):
        pl.step()
    pl.t = 12.0
    pl.refresh()
    assert pl.y[ix.Y_GRADE] == pytest.approx(0.13962634, abs=1e-8)  # on the hill
    pl.start_terrain_clock()  # the hill now starts 9.5 s from now
    pl.refresh()
    assert pl.y[ix.Y_GRADE] == 0.0
    pl.reset()
    pl.t = 12.0
    pl.refresh()
    assert pl.y[ix.Y_GRADE] == pytest.approx(0.13962634, abs=1e-8)
    forget_terrain(pl.c)
    assert pl.c[C_G_LO] == pl.c[C_G_HI] == 0.0
    assert C_EXP + b.EXP_CACHE_N <= NC
