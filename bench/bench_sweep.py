"""Sweep throughput: batched kernels against looping the single-run API, in one run.

    .venv/bin/python bench/bench_sweep.py [--n 2000] [--loop 40] [--config configs/paper-2010.toml]

Prints full 30 s drive-cycle simulations per second (the paper's "hard" cycle, 10 ms steps):

- looped ``bevhil.simulate`` (the single-run API, full plant, 10 ms x substeps <= tau_c,
  the same arithmetic as the batched full plant);
- batched full plant, serial and ``prange`` over configurations;
- batched quasi-static plant (current loop settled, one substep per 10 ms step);
- the whole metric set (cycle + 0-100 run + steady state) per configuration, batched.

The configurations differ (mass and gear ratio spread) so nothing is cached between rows.
Asserts nothing about time; compile time is excluded (one warm-up call each).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))

from bevhil.config import load_config, with_overrides  # noqa: E402
from bevhil.sim.offline import simulate  # noqa: E402
from bevhil.sweep import batch as bk  # noqa: E402
from bevhil.sweep.metrics import MetricOptions, prepare_batch, run_kernels  # noqa: E402


def configs(base, n, seed=1):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        out.append(with_overrides(base, vehicle={"mass_kg": float(rng.uniform(1300, 1900)),
                                                 "gear_ratio": float(rng.uniform(7, 11))}))
    return out


def cycle_rate(b, parallel):
    CY = np.zeros((b.n, bk.NCY))
    fn = bk.cycle_parallel if parallel else bk.cycle_serial
    args = (b.X0, b.P, b.G, b.BLEND, b.NSUB, b.cycle.grade_x, b.cycle.grade_rad, b.cycle.t,
            b.cycle.v, b.h, b.nsteps, b.drv_every, b.qs, CY)
    small = b.rows(0, min(b.n, 4))
    fn(small.X0, small.P, small.G, small.BLEND, small.NSUB, *args[5:13],
       np.zeros((small.n, bk.NCY)))  # compile / load
    t0 = time.perf_counter()
    fn(*args)
    return b.n / (time.perf_counter() - t0), CY


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="configurations per batched call")
    ap.add_argument("--loop", type=int, default=40, help="simulate() calls in the loop")
    ap.add_argument("--config", default="configs/paper-2010.toml")
    ap.add_argument("--cycle", default="hard")
    ap.add_argument("--step-ms", type=float, default=10.0)
    a = ap.parse_args()
    base = load_config(a.config)
    h = a.step_ms / 1e3
    cfgs = configs(base, a.n)
    print(f"{a.config}, cycle {a.cycle!r}, step {a.step_ms:g} ms, {os.cpu_count()} CPUs, "
          f"numba threads {__import__('numba').get_num_threads()}")

    simulate(cfgs[0], a.cycle, step_s=h)  # warm-up
    t0 = time.perf_counter()
    for cfg in cfgs[:a.loop]:
        simulate(cfg, a.cycle, step_s=h)
    loop_rate = a.loop / (time.perf_counter() - t0)
    print(f"  looped simulate() (full plant)          {loop_rate:10.1f} sims/s")

    rows = []
    for plant in ("full", "quasi-static"):
        opt = MetricOptions(cycle=a.cycle, step_s=h, plant=plant)
        b = prepare_batch(cfgs, opt)
        for parallel in (False, True):
            rate, _ = cycle_rate(b, parallel)
            label = f"batched {plant}, {'prange' if parallel else 'serial'}"
            print(f"  {label:40s}{rate:10.1f} sims/s   x{rate / loop_rate:6.1f} vs loop")
            rows.append((plant, parallel, rate))
        sub = b.rows(0, min(b.n, 4))
        run_kernels(sub, True)
        t0 = time.perf_counter()
        run_kernels(b, True)
        mr = b.n / (time.perf_counter() - t0)
        print(f"  {'all metrics, ' + plant + ', prange':40s}{mr:10.1f} configs/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
