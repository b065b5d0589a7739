"""The structure-of-arrays tiles (sweep/lanes.py) equal the row kernels (sweep/batch.py, bit
for bit the simulator) within LANES_RTOL: the tiles' tanh is a vectorizable series within 4
ulps of libm's, and everything else is the plant's arithmetic operation for operation
(docs/sweep.md, "The vector units"). Measured: 3e-16 relative at most."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bevhil.config import load_config, with_overrides
from bevhil.sweep import lanes
from bevhil._jit import njit
from bevhil.sweep.metrics import MetricOptions, prepare_batch, run_kernels

#: lanes against rows, relative (and absolute, for quantities that are 0): the tanh series'
#: few ulps, carried through a cycle, come to ~3e-16; 1e-9 is the bench's check too
LANES_RTOL = 1e-9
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


@pytest.mark.parametrize("plant,cycle", [("quasi-static", "hard"), ("quasi-static", "hill-up"),
                                         ("full", "hard")])
def test_lanes_equal_rows(plant, cycle):
    cfgs = _configs() if plant == "quasi-static" else _configs()[:6]
    b = prepare_batch(cfgs, MetricOptions(cycle=cycle, plant=plant, accel_time_limit_s=20.0))
    assert lanes.supported(b.cycle.grade_by_distance)
    ref = run_kernels(b, parallel=False, kernel="rows")
    got = run_kernels(b, parallel=True, kernel="lanes")
    for key in ("CY", "TA", "AC", "ST"):
        np.testing.assert_allclose(got[key], ref[key], rtol=LANES_RTOL, atol=LANES_ATOL,
                                   err_msg=key)
        np.testing.assert_array_equal(np.isnan(got[key]), np.isnan(ref[key]), err_msg=key)
    assert np.isfinite(got["TA"][:, 0]).mean() > 0.9  # most reached 50 km/h: times compared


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


def test_unknown_kernel_is_one_line():
    b = prepare_batch(_configs()[:1])
    with pytest.raises(ValueError, match="expected kernel one of lanes, rows, but got 'simd'"):
        run_kernels(b, kernel="simd")
