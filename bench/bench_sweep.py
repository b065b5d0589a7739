"""Sweep throughput: the lane tiles against the row kernels, the loop and FASTSim, in one run.

    .venv/bin/python bench/bench_sweep.py [--n 2048] [--loop 20] [--udds-n 256] [--repeat 3]
        [--vector-variants] [--config configs/paper-2010.toml]

Prints, for the paper's "hard" cycle (30 s) at 10 ms steps, full drive-cycle simulations per
second:

- looped ``bevhil.simulate`` (the single-run API, full plant, one core): the baseline;
- the row kernels (``sweep/batch.py``, one configuration after the other), serial and prange;
- the lane tiles (``sweep/lanes.py``, 32 configurations a tile), serial and prange, with
  the plant's arithmetic (``lanes-exact``, bit for bit the rows: the kernel before the fast
  arithmetic) and the fast arithmetic (``lanes``, the default: reciprocals, series tanh,
  fused multiply-adds; within docs/sweep.md's 1e-8 of the rows);
  for the full plant (current loop, substeps <= tau_c) and the quasi-static one;
- every metric per configuration (cycle + 0-100 run + steady state), lane tiles, prange;

then UDDS (1,369 s) at 0.1 s steps, quasi-static, every metric, configurations per second
per core (serial) and on all cores (prange), beside FASTSim 3's Renault Zoe on UDDS at its
1 s steps on one core (skipped with the reason when fastsim cannot be imported).

``--vector-variants`` reruns the lane tiles (quasi-static and full plant, serial) in child
processes with a fresh numba cache each: as built (the tiles ask LLVM for 512-bit vectors:
8 doubles on AVX-512); ``NUMBA_LOOP_VECTORIZE=0`` (no vector units: each lane scalar code);
``NUMBA_CPU_NAME=generic`` (x86-64 baseline, SSE2: 2 doubles a vector); the host without
AVX-512 (``NUMBA_CPU_FEATURES=<host>,-avx512f``: AVX2, 4 doubles). Each compiles for a
minute or two.

The configurations differ (mass and gear ratio spread). Asserts nothing about time;
compile time is excluded (one warm-up call each); each figure is the best of ``--repeat``
timed calls (the one least disturbed by other tenants of a shared machine), the rate at
their median wall time beside it for the hard cycle's figures. Checks that
lanes and rows agree (exact tiles: bit for bit; fast: within 1e-8 relative, on the raw
cycle outputs).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))

from bevhil.config import load_config, with_overrides  # noqa: E402
from bevhil.sim.offline import simulate  # noqa: E402
from bevhil.sweep import batch as bk  # noqa: E402
from bevhil.sweep import lanes  # noqa: E402
from bevhil.sweep.metrics import MetricOptions, prepare_batch, run_kernels  # noqa: E402


def configs(base, n, seed=1):
    rng = np.random.default_rng(seed)
    return [with_overrides(base, vehicle={"mass_kg": float(rng.uniform(1300, 1900)),
                                          "gear_ratio": float(rng.uniform(7, 11))})
            for _ in range(n)]


def cycle_rows(b, parallel):
    CY = np.zeros((b.n, bk.NCY))
    fn = bk.cycle_parallel if parallel else bk.cycle_serial
    fn(b.X0, b.P, b.G, b.BLEND, b.NSUB, b.cycle.grade_x, b.cycle.grade_rad, b.cycle.t,
       b.cycle.v, b.h, b.nsteps, b.drv_every, b.qs, CY)
    return CY


def cycle_lanes(b, parallel, exact=False):
    CY = np.zeros((b.n, bk.NCY))
    args = (b.X0, b.P, b.G, b.BLEND, int(b.NSUB[0]), b.cycle.grade_x, b.cycle.grade_rad,
            b.cycle.t, b.cycle.v, b.h, b.nsteps, b.drv_every, b.qs, CY)
    if exact:
        fn = lanes.cycle_parallel_exact if parallel else lanes.cycle_serial_exact
        fn(*args, lanes.W)
    else:
        fn = lanes.cycle_parallel if parallel else lanes.cycle_serial
        fn(*args)
    return CY


REPEAT = 3  # timed calls per figure: the best is printed (--repeat)


def best_time(fn, *args):
    """The shortest wall time of REPEAT calls of ``fn(*args)`` (the least disturbed by the
    other tenants of a shared machine, as ``timeit`` takes the minimum), the process CPU
    time (all threads) of that call, the last result, and the median wall time (how
    disturbed the calls were)."""
    best, cpu, out, walls = math.inf, math.inf, None, []
    for _ in range(REPEAT):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn(*args)
        t, c = time.perf_counter() - t0, time.process_time() - c0
        walls.append(t)
        if t < best:
            best, cpu = t, c
    return best, cpu, out, float(np.median(walls))


def rate(fn, b, parallel, warm=4):
    """Configurations per second of ``fn`` on ``b`` (best of REPEAT), per CPU second (the
    threads' CPU time: what each core did while it ran; times the cores, what the machine
    does with no other tenant), its output, and the rate at the median wall time."""
    fn(b.rows(0, min(b.n, warm)), parallel)  # compile / load from the cache
    t, cpu, out, med = best_time(fn, b, parallel)
    return b.n / t, b.n / cpu, out, b.n / med


def fastsim_udds(runs: int) -> tuple[float | None, str]:
    """FASTSim 3 Renault Zoe on UDDS (1 s steps): runs/s on one core, the best of REPEAT
    timings of ``runs`` runs each (as bevhil's figures: the least disturbed), or None and
    why."""
    try:
        import fastsim  # noqa: PLC0415  (optional: the bench's comparison only)
    except ImportError as exc:
        return None, f"fastsim not importable ({exc})"
    veh = fastsim.Vehicle.from_resource("2022_Renault_Zoe_ZE50_R135.yaml")
    cyc = fastsim.Cycle.from_resource("udds.csv")

    def drive():
        for _ in range(runs):
            fastsim.SimDrive(veh, cyc).run()  # (``walk``, its older name, is deprecated)

    fastsim.SimDrive(veh, cyc).run()  # warm-up
    t, _, _, _ = best_time(drive)
    return runs / t, f"fastsim {fastsim.__version__}, Renault Zoe ZE50, best of {REPEAT}"


def lane_rate_child(config: str, n: int) -> None:
    """--child: print the lane tiles' serial rates (quasi-static, full) as JSON (one line)."""
    import numba  # noqa: PLC0415

    cfgs = configs(load_config(config), n)
    out = {"cpu": numba.config.CPU_NAME or "host", "vectorize": numba.config.LOOP_VECTORIZE}
    for plant in ("quasi-static", "full"):
        b = prepare_batch(cfgs, MetricOptions(cycle="hard", step_s=0.01, plant=plant))
        out[plant] = rate(cycle_lanes, b, False)[0]
    print(json.dumps(out))


def vector_variants(config: str, n: int) -> None:
    import llvmlite.binding as llb  # noqa: PLC0415

    feats = llb.get_host_cpu_features().flatten()
    variants = [("as built (host CPU, 512-bit vectors asked for)", {}),
                ("NUMBA_LOOP_VECTORIZE=0 (scalar lanes)", {"NUMBA_LOOP_VECTORIZE": "0"}),
                ("NUMBA_CPU_NAME=generic (SSE2, 2 doubles)", {"NUMBA_CPU_NAME": "generic"}),
                ("host without AVX-512 (AVX2, 4 doubles)", {"NUMBA_CPU_FEATURES":
                                                            feats + ",-avx512f"})]
    print("  lane tiles, serial, by code generation (fresh cache each), sims/s:")
    print(f"    {'':55s}{'quasi-static':>14s}{'full':>10s}")
    for label, env in variants:
        with tempfile.TemporaryDirectory() as cache:
            e = dict(os.environ, NUMBA_CACHE_DIR=cache, **env)
            out = subprocess.run([sys.executable, __file__, "--child", "--config", config,
                                  "--n", str(n)], env=e, capture_output=True, text=True)
        if out.returncode != 0:
            print(f"    {label:55s} failed: {out.stderr.strip().splitlines()[-1]}")
            continue
        r = json.loads(out.stdout.strip().splitlines()[-1])
        print(f"    {label:55s}{r['quasi-static']:14.1f}{r['full']:10.1f}")


def main() -> int:
    global REPEAT
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2048, help="configurations per batched call")
    ap.add_argument("--loop", type=int, default=20, help="simulate() calls in the loop")
    ap.add_argument("--udds-n", type=int, default=256, help="configurations on UDDS")
    ap.add_argument("--fastsim-runs", type=int, default=20)
    ap.add_argument("--repeat", type=int, default=REPEAT,
                    help="timed calls per figure, the best printed")
    ap.add_argument("--config", default="configs/paper-2010.toml")
    ap.add_argument("--vector-variants", action="store_true")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    REPEAT = max(1, a.repeat)
    if a.child:
        lane_rate_child(a.config, a.n)
        return 0
    import numba  # noqa: PLC0415

    base = load_config(a.config)
    cfgs = configs(base, a.n)
    print(f"{a.config}, {os.cpu_count()} CPUs, numba threads {numba.get_num_threads()}, "
          f"load average {os.getloadavg()[0]:.1f} at the start")
    print("hard cycle (30 s), 10 ms steps, full 30 s simulations per second:")
    simulate(cfgs[0], "hard", step_s=0.01)  # warm-up
    t0 = time.perf_counter()
    for cfg in cfgs[:a.loop]:
        simulate(cfg, "hard", step_s=0.01)
    loop = a.loop / (time.perf_counter() - t0)
    print(f"  {'looped simulate() (full plant, 1 core)':44s}{loop:10.1f} sims/s")
    for plant in ("full", "quasi-static"):
        b = prepare_batch(cfgs, MetricOptions(cycle="hard", step_s=0.01, plant=plant))
        ref = None
        def exact_lanes(b, parallel):
            return cycle_lanes(b, parallel, exact=True)

        for kname, fn, tol in (("rows", cycle_rows, 0.0), ("lanes-exact", exact_lanes, 0.0),
                               ("lanes", cycle_lanes, 1e-8)):
            for parallel in (False, True):
                r, rc, cy, rm = rate(fn, b, parallel)
                label = f"{kname} {plant}, {'prange' if parallel else 'serial'}"
                if ref is None:
                    ref, dev = cy, 0.0
                else:
                    dev = float(np.max(np.abs(cy - ref) / np.maximum(np.abs(ref), 1e-6)))
                    assert dev <= tol, f"{label}: {dev:.2e} from rows serial"
                print(f"  {label:44s}{r:10.1f} sims/s   x{r / loop:6.1f} vs loop"
                      f"   {rc:9.1f} per CPU-s   median {rm:9.1f}"
                      f"   (max rel. dev. from rows serial {dev:.1e})")
        for kernel in ("lanes-exact", "lanes"):
            run_kernels(b.rows(0, 4), True, kernel)
            t, cpu, _, med = best_time(run_kernels, b, True, kernel)
            mr = b.n / t
            print(f"  {'all metrics, ' + kernel + ' ' + plant + ', prange':44s}{mr:10.1f} "
                  f"configs/s   {b.n / cpu:9.1f} per CPU-s   median {b.n / med:9.1f}")

    print("UDDS (1369 s), quasi-static, every metric per configuration:")
    try:
        ub = prepare_batch(cfgs[:a.udds_n], MetricOptions(cycle="udds", step_s=0.1))
    except Exception as exc:  # the cycle needs fastsim's data: say why and go on
        print(f"  skipped: {exc}")
        ub = None
    if ub is not None:
        for kernel in ("lanes-exact", "lanes"):
            run_kernels(ub.rows(0, 4), False, kernel)
            run_kernels(ub.rows(0, 4), True, kernel)
            u1 = ub.n / best_time(run_kernels, ub, False, kernel)[0]
            t, cpu, _, _ = best_time(run_kernels, ub, True, kernel)
            u2 = ub.n / t
            print(f"  {'bevhil ' + kernel + ', 0.1 s steps, serial (1 core)':44s}{u1:10.1f}"
                  " configs/s")
            print(f"  {'bevhil ' + kernel + ', 0.1 s steps, prange (all cores)':44s}"
                  f"{u2:10.1f} configs/s   {ub.n / cpu:9.1f} per CPU-s")
        fs, why = fastsim_udds(a.fastsim_runs)
        if fs is None:
            print(f"  FASTSim skipped: {why}")
        else:
            print(f"  {'FASTSim, 1 s steps, 1 core':44s}{fs:10.1f} runs/s   ({why})")
            print(f"  bevhil per core / FASTSim per core: x{u1 / fs:.1f} "
                  f"(target x10), at 10x finer steps")
    if a.vector_variants:
        vector_variants(a.config, min(a.n, 512))
    print(f"load average {os.getloadavg()[0]:.1f} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
