"""The batched kernels equal the single-run API bit for bit, and rows do not interact."""

from __future__ import annotations

import numpy as np
import pytest

from bevhil.config import load_config, with_overrides
from bevhil.sim.offline import simulate
from bevhil.sweep import batch as bk
from bevhil.sweep.metrics import MetricOptions, prepare_batch, run_kernels


def _configs():
    base = load_config("configs/bev-realistic.toml")
    paper = load_config("configs/paper-2010.toml")
    return [paper, base,
            with_overrides(base, vehicle={"mass_kg": 1450.0, "gear_ratio": 10.5},
                           battery={"cells_parallel": 12}),
            with_overrides(paper, motor={"current_loop_time_constant_s": 0.004})]


def _run_cycle(b, parallel):
    CY = np.zeros((b.n, bk.NCY))
    fn = bk.cycle_parallel if parallel else bk.cycle_serial
    fn(b.X0, b.P, b.G, b.BLEND, b.NSUB, b.cycle.grade_x, b.cycle.grade_rad, b.cycle.t,
       b.cycle.v, b.h, b.nsteps, b.drv_every, b.qs, CY)
    return CY


@pytest.mark.parametrize("cycle", ["hard", "hill-up"])
@pytest.mark.parametrize("parallel", [False, True])
def test_batched_full_plant_equals_simulate_bitwise(cycle, parallel):
    cfgs = _configs()
    b = prepare_batch(cfgs, MetricOptions(cycle=cycle, plant="full", step_s=0.01))
    CY = _run_cycle(b, parallel)
    for i, cfg in enumerate(cfgs):
        tr = simulate(cfg, cycle, step_s=0.01)
        assert tr.completed and CY[i, bk.CY_STEPS] == b.nsteps
        assert tr.substeps == b.NSUB[i]
        last = {name: tr[name][-1] for name in ("soc", "position_m", "e_pack_j", "e_chemical_j",
                                                 "e_brake_j", "e_resist_j", "e_copper_j",
                                                 "e_converter_j")}
        assert CY[i, bk.CY_SOC1] == last["soc"]
        assert CY[i, bk.CY_DIST] == last["position_m"]
        assert CY[i, bk.CY_E_PACK] == last["e_pack_j"]
        assert CY[i, bk.CY_E_CHEM] == last["e_chemical_j"]
        assert CY[i, bk.CY_E_BRAKE] == last["e_brake_j"]
        assert CY[i, bk.CY_E_RES] == last["e_resist_j"]
        assert CY[i, bk.CY_E_CU] == last["e_copper_j"]
        assert CY[i, bk.CY_E_CONV] == last["e_converter_j"]
        err = np.max(np.abs(tr["desired_speed_m_s"] - tr["vehicle_speed_m_s"])[:-1])
        assert CY[i, bk.CY_MAX_ERR] == pytest.approx(err, abs=0.05)


@pytest.mark.parametrize("plant", ["quasi-static", "full"])
def test_parallel_serial_and_single_rows_agree_bitwise(plant):
    cfgs = _configs()
    opt = MetricOptions(cycle="hard", plant=plant)
    b = prepare_batch(cfgs, opt)
    par = run_kernels(b, parallel=True)
    ser = run_kernels(b, parallel=False)
    for key in par:
        np.testing.assert_array_equal(par[key], ser[key])
    for i in range(b.n):  # a row alone gives the same result as inside the batch
        one = run_kernels(b.rows(i, i + 1), parallel=False)
        for key in par:
            np.testing.assert_array_equal(one[key][0], par[key][i])


def test_inputs_are_not_modified():
    b = prepare_batch(_configs()[:2], MetricOptions())
    X0, P = b.X0.copy(), b.P.copy()
    run_kernels(b)
    np.testing.assert_array_equal(X0, b.X0)
    np.testing.assert_array_equal(P, b.P)
