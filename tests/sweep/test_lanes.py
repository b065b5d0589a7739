"""The structure-of-arrays tiles (sweep/lanes.py) equal the row kernels (sweep/batch.py, bit
for bit the simulator): bit for bit too (docs/sweep.md)."""

from __future__ import annotations

import numpy as np
import pytest

from bevhil.config import load_config, with_overrides
from bevhil.sweep import lanes
from bevhil.sweep.metrics import MetricOptions, prepare_batch, run_kernels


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


@pytest.mark.parametrize("plant,cycle", [("quasi-static", "hard"), ("quasi-static", "hill-up"),
                                         ("full", "hard")])
def test_lanes_equal_rows(plant, cycle):
    cfgs = _configs() if plant == "quasi-static" else _configs()[:6]
    b = prepare_batch(cfgs, MetricOptions(cycle=cycle, plant=plant, accel_time_limit_s=20.0))
    assert lanes.supported(b.cycle.grade_by_distance)
    ref = run_kernels(b, parallel=False, kernel="rows")
    got = run_kernels(b, parallel=True, kernel="lanes")
    for key in ("CY", "TA", "AC", "ST"):
        np.testing.assert_array_equal(got[key], ref[key], err_msg=key)
    assert np.isfinite(got["TA"][:, 0]).mean() > 0.9  # most reached 50 km/h: times compared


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
    got = run_kernels(b, parallel=True, kernel="lanes")
    assert (ref["CY"][:, 0] < b.nsteps).sum() >= 2  # runs that end early are in the set
    for key in ("CY", "TA", "AC"):
        np.testing.assert_array_equal(got[key], ref[key], err_msg=key)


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


def test_unknown_kernel_is_one_line():
    b = prepare_batch(_configs()[:1])
    with pytest.raises(ValueError, match="expected kernel one of lanes, rows, but got 'simd'"):
        run_kernels(b, kernel="simd")
