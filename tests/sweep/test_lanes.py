"""The structure-of-arrays tiles (sweep/lanes.py) against the row kernels (sweep/batch.py, bit
for bit the simulator): the exact tiles bit for bit, the fast ones (the default) within
LANES_RTOL on every metric, and bit for bit where the plant is ill-conditioned, which they
redo exactly (docs/sweep.md, "Tolerance")."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bevhil._jit import njit
from bevhil.config import load_config, with_overrides
from bevhil.sweep import batch as bk
from bevhil.sweep import lanes
from bevhil.sweep.metrics import (
    MetricOptions,
    derive,
    ill_conditioned,
    prepare_batch,
    redo_width,
    run_kernels,
)

#: fast tiles against rows, relative, on every metric and raw output (docs/sweep.md): the
#: reciprocals, fused multiply-adds and the tanh series are each within a few ulps; carried
#: through a cycle they come to <= 4.3e-10 (quasi-static, below) and <= 6.1e-14 (full
#: plant): 1e-8 leaves a margin of 20
LANES_RTOL = 1e-8
#: absolute floor for outputs that are 0 (no friction braking, ...): J, m, s, m/s
LANES_ATOL = 1e-9


def _configs():
    base = load_config("configs/bev-realistic.toml")
    paper = load_config("configs/paper-2010.toml")
    rng = np.random.default_rng(7)
    out = [paper, base,
           with_overrides(base, vehicle={"mass_kg": 1450.0, "gear_ratio": 10.5},
                          battery={"cells_parallel": 12}),
           with_overrides(paper, motor={"current_loop_time_constant_s": 0.004})]
    for i in range(33):  # two tiles, the second one partly filled
        cfg = base if i % 2 else paper
        out.append(with_overrides(cfg, vehicle={"mass_kg": float(rng.uniform(1200, 2000)),
                                                "gear_ratio": float(rng.uniform(6, 12))},
                                  battery={"cells_parallel": int(rng.integers(4, 14))}))
    return out


def _spread(n, seed):
    """``n`` more configurations of both cars: mass, gear, N_p, I_peak, v_eps spread."""
    cars = (load_config("configs/paper-2010.toml"), load_config("configs/bev-realistic.toml"))
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        cfg = cars[i % 2]
        out.append(with_overrides(
            cfg, vehicle={"mass_kg": float(rng.uniform(1100, 2300)),
                          "gear_ratio": float(rng.uniform(5, 13))},
            battery={"cells_parallel": int(rng.integers(3, 16))},
            motor={"peak_current_a": float(cfg.motor.peak_current_a * rng.uniform(0.6, 1.4))}))
    return out


def _assert_within(got, ref, b, opt):
    """Every raw output and every derived metric of ``got`` within LANES_RTOL of ``ref``;
    step counts, completion and which values are finite identical."""
    for key in ("CY", "TA", "AC", "ST"):
        np.testing.assert_array_equal(np.isfinite(got[key]), np.isfinite(ref[key]),
                                      err_msg=key)
        fin = np.isfinite(ref[key])
        np.testing.assert_allclose(got[key][fin], ref[key][fin], rtol=LANES_RTOL,
                                   atol=LANES_ATOL, err_msg=key)
    np.testing.assert_array_equal(got["CY"][:, bk.CY_STEPS], ref["CY"][:, bk.CY_STEPS])
    dg, dr = derive(b, got, opt), derive(b, ref, opt)
    for name in dr:
        a, g = np.asarray(dr[name]), np.asarray(dg[name])
        if a.dtype.kind in "bi":
            np.testing.assert_array_equal(g, a, err_msg=name)
            continue
        np.testing.assert_array_equal(np.isfinite(g), np.isfinite(a), err_msg=name)
        fin = np.isfinite(a)
        np.testing.assert_allclose(g[fin], a[fin], rtol=LANES_RTOL, atol=LANES_ATOL,
                                   err_msg=name)


@pytest.mark.parametrize("plant,cycle", [("quasi-static", "hard"), ("quasi-static", "hill-up"),
                                         ("full", "hard")])
def test_exact_lanes_equal_rows(plant, cycle):
    cfgs = _configs() if plant == "quasi-static" else _configs()[:6]
    b = prepare_batch(cfgs, MetricOptions(cycle=cycle, plant=plant, accel_time_limit_s=20.0))
    assert lanes.supported(b.cycle.grade_by_distance)
    ref = run_kernels(b, parallel=False, kernel="rows")
    got = run_kernels(b, parallel=True, kernel="lanes-exact")
    for key in ("CY", "TA", "AC", "ST"):
        np.testing.assert_array_equal(got[key], ref[key], err_msg=key)
    assert np.isfinite(got["TA"][:, 0]).mean() > 0.9  # most reached 50 km/h: times compared


@pytest.mark.parametrize("plant,cycle", [("quasi-static", "hard"), ("quasi-static", "hill-up"),
                                         ("full", "hard"), ("full", "hill-up")])
def test_fast_lanes_within_tolerance_of_rows(plant, cycle):
    cfgs = _configs() + _spread(27, 11) if plant == "quasi-static" else _configs()[:12]
    opt = MetricOptions(cycle=cycle, plant=plant, accel_time_limit_s=20.0)
    b = prepare_batch(cfgs, opt)
    ref = run_kernels(b, parallel=False, kernel="rows")
    got = run_kernels(b, parallel=True, kernel="lanes")
    _assert_within(got, ref, b, opt)
    assert np.isfinite(got["TA"][:, 0]).mean() > 0.8  # most reached 50 km/h: times compared
    assert not np.array_equal(got["CY"], ref["CY"])  # the fast arithmetic is the one tested


def test_lanes_equal_rows_on_udds_where_batteries_run_empty():
    # UDDS at 0.1 s: a few of these configurations run empty within the cycle or ride the
    # SOC limit, where the plant is ill-conditioned (an ulp of v_eps moves the rows' results
    # by 6%): any arithmetic that is not the plant's, e.g. a tanh a few ulps off, shows here;
    # and the three runs that end early end where the plant's E_CVAR account overflows
    cfgs = _configs()
    try:
        b = prepare_batch(cfgs, MetricOptions(cycle="udds", step_s=0.1, plant="quasi-static",
                                              accel_time_limit_s=20.0))
    except Exception as exc:  # the cycle comes with the optional fastsim package
        pytest.skip(f"udds unavailable: {exc}")
    ref = run_kernels(b, parallel=False, kernel="rows")
    got = run_kernels(b, parallel=True, kernel="lanes-exact")
    assert (ref["CY"][:, 0] < b.nsteps).sum() >= 2  # runs that end early are in the set
    for key in ("CY", "TA", "AC"):
        np.testing.assert_array_equal(got[key], ref[key], err_msg=key)
    # exact tiles narrower than W (a redo spreads its configurations over the threads in
    # tiles of a multiple of VEC, and a tile advances only its own lanes): the same bits
    assert np.all(b.NSUB == b.NSUB[0])
    for width in (lanes.VEC, 3 * lanes.VEC):
        cy, ta, ac = np.zeros_like(ref["CY"]), np.zeros_like(ref["TA"]), np.zeros_like(ref["AC"])
        lanes.cycle_parallel_exact(b.X0, b.P, b.G, b.BLEND, int(b.NSUB[0]), b.cycle.grade_x,
                                   b.cycle.grade_rad, b.cycle.t, b.cycle.v, b.h, b.nsteps,
                                   b.drv_every, b.qs, cy, width)
        lanes.accel_parallel_exact(b.X0, b.P, b.TORQUE, int(b.NSUB[0]), b.h, b.accel_steps,
                                   b.qs, b.targets, ta, ac, width)
        for key, v in (("CY", cy), ("TA", ta), ("AC", ac)):
            np.testing.assert_array_equal(v, ref[key], err_msg=f"{key}, width {width}")
    # the fast tiles: the ill-conditioned runs (they include every one that ends early, and
    # without the redo they would be off by up to 46% here) bit for bit, the others within
    # the tolerance
    opt = MetricOptions(cycle="udds", step_s=0.1, plant="quasi-static", accel_time_limit_s=20.0)
    fast = run_kernels(b, parallel=True, kernel="lanes")
    bad = ill_conditioned(b, ref["CY"])
    assert bad.sum() >= 5 and np.all(bad[ref["CY"][:, 0] < b.nsteps])
    for key in ("CY", "TA", "AC"):
        np.testing.assert_array_equal(fast[key][bad], ref[key][bad], err_msg=key)
    _assert_within(fast, ref, b, opt)


@njit
def _tanh_all(x, out):
    for i in range(x.shape[0]):
        out[i] = lanes._tanh_poly(x[i])


def test_tanh_series_within_4_ulps_of_libm():
    rng = np.random.default_rng(3)
    mags = np.concatenate([rng.uniform(0, 25, 100_000), rng.uniform(0, 1, 100_000),
                           10.0 ** rng.uniform(-300, 1.5, 100_000)])
    x = np.concatenate([mags, -mags, [0.0, -0.0, 19.0, 20.0, 21.0, 1e300, 5e-324]])
    got = np.empty_like(x)
    _tanh_all(x, got)
    ref = np.array([math.tanh(v) for v in x])
    ulps = np.abs(got - ref) / np.spacing(np.abs(ref))
    assert ulps.max() <= 4.0, x[np.argmax(ulps)]
    assert np.all(got[np.abs(x) >= 20.0] == np.sign(x[np.abs(x) >= 20.0]))  # +-1 exactly
    assert np.all(np.signbit(got) == np.signbit(ref))  # tanh(-0.0) is -0.0
    special = np.array([np.inf, -np.inf, np.nan])
    out = np.empty(3)
    _tanh_all(special, out)
    assert out[0] == 1.0 and out[1] == -1.0 and np.isnan(out[2])


def test_lanes_rows_do_not_interact():
    cfgs = _configs()[:5]
    b = prepare_batch(cfgs, MetricOptions(cycle="hard", accel_time_limit_s=20.0))
    allr = run_kernels(b, parallel=False)
    for i in range(b.n):
        one = run_kernels(b.rows(i, i + 1), parallel=False)
        for key in allr:
            np.testing.assert_array_equal(one[key][0], allr[key][i])


def test_distance_terrain_takes_the_row_kernels():
    cfgs = _configs()[:3]
    opt = MetricOptions(cycle="hill-up", grade_index="distance", accel_time_limit_s=10.0)
    b = prepare_batch(cfgs, opt)
    assert not lanes.supported(b.cycle.grade_by_distance)
    got = run_kernels(b, parallel=False, kernel="lanes")
    ref = run_kernels(b, parallel=False, kernel="rows")
    for key in got:
        np.testing.assert_array_equal(got[key], ref[key])


def test_redo_width_spreads_a_few_configurations_over_the_threads():
    assert redo_width(12, 2) == lanes.VEC  # two tiles of 8 and 4 lanes, one a thread
    assert redo_width(12, 1) == 2 * lanes.VEC  # serial: one tile of 12 (16 lanes)
    assert redo_width(40, 2) == 3 * lanes.VEC
    assert redo_width(1000, 2) == lanes.W
    assert redo_width(1, 8) == lanes.VEC


def test_unknown_kernel_is_one_line():
    b = prepare_batch(_configs()[:1])
    with pytest.raises(ValueError, match="expected kernel one of lanes, lanes-exact, rows, but got 'simd'"):
        run_kernels(b, kernel="simd")
