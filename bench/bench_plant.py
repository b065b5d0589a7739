"""Plant performance benchmark (issue 2, section 7). Prints numbers; asserts nothing on time.

    .venv/bin/python bench/bench_plant.py [--quick]

(a) the 30 s hill-up cycle at 1 ms steps: ``bevhil.simulate`` against scipy ``solve_ivp``
    RK45 at rtol = atol = 1e-7 on the same model, in the same run, twice: with bevhil's own
    compiled right-hand side (``model.prepare`` once per 10 ms driver period, then
    ``model.dynamics(exact=True)`` in a small njit wrapper) and with the pure-Python reference
    of tests/sim/test_reference_solve_ivp.py. Both integrate segment by segment over each
    driver period with the torque request (and the grade) held, the PID in between. bevhil
    is timed as the best of at least 7 calls and 4 s of calls (the median is printed too):
    on this shared VM a core's speed changes for seconds at a time.
(b) one plant step called from Python as the real-time loop does (``Plant(cfg, 1e-3).step()``):
    median / p99 over 100k individually timed calls, and allocation per step (tracemalloc
    snapshot diff and numba's NRT allocation counters over 10k steps).
(c) a fresh process to its first step with the numba cache warm (best of 3), and cold
    (``NUMBA_CACHE_DIR`` pointed at an empty directory).

Targets (issue 2): bevhil >= 10x faster than solve_ivp RK45, >= 5,000x real time; one step
<= 3 us median, no allocation; fresh process to first step <= 1.5 s. Printed PASS/MISS.
"""

from __future__ import annotations

import argparse
import gc
import importlib.util
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numba
import numpy as np
import scipy
from scipy.integrate import solve_ivp

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper-2010.toml"
REF_PATH = ROOT / "tests" / "sim" / "test_reference_solve_ivp.py"

import bevhil  # noqa: E402
from bevhil._jit import njit  # noqa: E402
from bevhil.config import load_config  # noqa: E402
from bevhil.integrate.rk4 import plant_step  # noqa: E402
from bevhil.plant import indices as ix  # noqa: E402
from bevhil.plant.model import NC, dynamics, prepare  # noqa: E402
from bevhil.plant.params import build_params, initial_state  # noqa: E402
from bevhil.sim.driver import NS, driver_gains, driver_update  # noqa: E402
from bevhil.sim.scenarios import get_scenario  # noqa: E402


def _load_reference():
    spec = importlib.util.spec_from_file_location("bevhil_reference", REF_PATH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"


# ---- (a) offline cycle ---------------------------------------------------------------------


@njit
def bevhil_rhs(t, x, c, p, gx, gy):
    """bevhil's own continuous dynamics (cell functions exact) for the held sample ``c``."""
    dx = np.empty(x.shape[0])
    y = np.empty(ix.NY)
    dynamics(t, x, c, p, gx, gy, dx, y, False, True)
    return dx


def solve_ivp_bevhil_rhs(cfg, sc, rtol=1e-7, atol=1e-7, method="RK45"):
    """The hill-up cycle with solve_ivp on bevhil's compiled RHS; returns (x_end, nfev)."""
    p = build_params(cfg, grade_by_distance=sc.grade_by_distance)
    gx = np.ascontiguousarray(sc.grade_x, dtype=np.float64)
    gy = np.ascontiguousarray(sc.grade_rad, dtype=np.float64)
    g = driver_gains(cfg)
    dt = cfg.driver.period_s
    g[5] = dt
    ds = np.zeros(NS)
    x = initial_state(cfg)
    u = np.zeros(ix.NU)
    u[ix.U_MODE] = ix.MODE_TORQUE
    c = np.zeros(NC)
    r_g = cfg.vehicle.tire_radius_m / cfg.vehicle.gear_ratio
    n = int(round(sc.duration_s / dt))
    nfev = 0

    def fun(t, xx):
        return bevhil_rhs(t, xx, c, p, gx, gy)

    for j in range(n):
        t0 = j * dt
        v_des = float(np.interp(t0, sc.cycle_t, sc.cycle_v))
        u[ix.U_TORQUE] = driver_update(v_des, x[ix.X_OMEGA] * r_g, g, ds)
        # the grade of the segment's own interval, held (9.5 s, 20.5 s are segment edges)
        u[ix.U_GRADE] = float(np.interp(t0 + 0.5 * dt, sc.grade_x, sc.grade_rad))
        prepare(t0, x, u, p, gx, gy, c)
        sol = solve_ivp(fun, (t0, t0 + dt), x, method=method, rtol=rtol, atol=atol)
        assert sol.success, sol.message
        nfev += sol.nfev
        x = np.ascontiguousarray(sol.y[:, -1])
    return x, nfev


def best_of(fn, n):
    best = math.inf
    out = None
    for _ in range(n):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def bench_offline(quick: bool) -> dict:
    ref_mod = _load_reference()
    cfg = load_config(PAPER)
    sc = get_scenario("hill-up", "time")
    n_bev = 3 if quick else 7
    n_ivp = 1 if quick else 2

    bevhil.simulate(PAPER, "hill-up", step_s=1e-3)  # warm-up (cache load / compile)
    kernel = []
    total = []
    tr = None
    # best of at least n_bev runs and at least `window` seconds: on this shared VM the
    # speed of a core changes for seconds at a time (neighbours), and 7 runs take 50 ms
    window = 1.0 if quick else 4.0
    t_start = time.perf_counter()
    while len(total) < n_bev or time.perf_counter() - t_start < window:
        t0 = time.perf_counter()
        tr = bevhil.simulate(PAPER, "hill-up", step_s=1e-3)
        total.append(time.perf_counter() - t0)
        kernel.append(tr.wall_s)
    n_bev = len(total)
    bev_kernel = min(kernel)
    bev_total = min(total)
    bev_total_median = float(np.median(total))
    # the same with the Config object (no file at all) for comparison
    t_cfg = []
    for _ in range(n_bev // 4 + 1):
        t0 = time.perf_counter()
        bevhil.simulate(cfg, "hill-up", step_s=1e-3)
        t_cfg.append(time.perf_counter() - t0)

    solve_ivp_bevhil_rhs(cfg, sc, rtol=1e-3, atol=1e-3)  # compile the njit wrapper
    ivp_jit, (x_end, nfev_jit) = best_of(lambda: solve_ivp_bevhil_rhs(cfg, sc), n_ivp)
    ivp_py, ref = best_of(
        lambda: ref_mod.reference_run(cfg, sc, method="RK45", rtol=1e-7, atol=1e-7), n_ivp)

    r = {
        "bev_kernel": bev_kernel, "bev_total": bev_total, "n_bev": n_bev, "n_ivp": n_ivp,
        "bev_total_median": bev_total_median, "bev_cfg": min(t_cfg),
        "ivp_jit": ivp_jit, "nfev_jit": nfev_jit, "ivp_py": ivp_py, "nfev_py": ref["nfev"],
        "duration": tr.duration_s,
        "soc_bev": float(tr["soc"][-1]), "soc_ivp_jit": float(x_end[ix.X_SOC]),
        "soc_ivp_py": float(ref["soc"][-1]),
    }
    r["rtf"] = r["duration"] / bev_total
    r["rtf_kernel"] = r["duration"] / bev_kernel
    r["x_jit"] = ivp_jit / bev_total
    r["x_py"] = ivp_py / bev_total
    print("(a) 30 s hill-up cycle, 1 ms steps (30 000 RK4 steps, driver every 10 ms)")
    print(f"    bevhil.simulate        best of {n_bev}: {bev_total * 1e3:8.1f} ms total call "
          f"(median {bev_total_median * 1e3:.1f} ms; from a Config object "
          f"{r['bev_cfg'] * 1e3:.1f} ms), {bev_kernel * 1e3:.1f} ms in the kernel")
    print(f"    real-time factor        {r['rtf']:,.0f}x (kernel only {r['rtf_kernel']:,.0f}x)"
          f"  target >= 5,000x: {verdict(r['rtf'] >= 5000)}")
    print(f"    solve_ivp RK45 1e-7, bevhil njit RHS, best of {n_ivp}: {ivp_jit:7.2f} s "
          f"({nfev_jit} RHS calls) -> bevhil {r['x_jit']:,.0f}x faster  "
          f"target >= 10x: {verdict(r['x_jit'] >= 10)}")
    print(f"    solve_ivp RK45 1e-7, pure-Python RHS, best of {n_ivp}: {ivp_py:7.2f} s "
          f"({ref['nfev']} RHS calls) -> bevhil {r['x_py']:,.0f}x faster  "
          f"target >= 10x: {verdict(r['x_py'] >= 10)}")
    print(f"    final SOC: bevhil {r['soc_bev']:.7f}, solve_ivp/njit {r['soc_ivp_jit']:.7f}, "
          f"solve_ivp/Python {r['soc_ivp_py']:.7f}")
    return r


# ---- (b) one step from Python --------------------------------------------------------------


@njit
def _steps_in_numba(n, t, h, nsub, x, u, p, gx, gy, c, work, y):
    for i in range(n):
        plant_step(t + i * h, h, nsub, x, u, p, gx, gy, c, work, y)


def bench_step(quick: bool) -> dict:
    from bevhil.sim.plant import Plant

    cfg = load_config(PAPER)
    pl = Plant(cfg, 1e-3)
    pl.warm_up()
    pl.command(ix.MODE_TORQUE, torque_nm=60.0)
    step = pl.step
    for _ in range(20_000):  # warm caches and branch predictors
        step()
    n = 20_000 if quick else 100_000
    clock = time.perf_counter_ns
    samples = np.empty(n, dtype=np.int64)
    gc.disable()
    try:
        for i in range(n):
            t0 = clock()
            step()
            samples[i] = clock() - t0
        t0 = clock()
        for _ in range(n):
            step()
        batch = (clock() - t0) / n
    finally:
        gc.enable()
    # the timer's own cost, to read the numbers
    t_over = np.empty(10_000, dtype=np.int64)
    for i in range(10_000):
        t0 = clock()
        t_over[i] = clock() - t0
    med = float(np.median(samples)) / 1e3
    p99 = float(np.percentile(samples, 99)) / 1e3
    p999 = float(np.percentile(samples, 99.9)) / 1e3

    # allocation: tracemalloc (Python heap) and numba NRT (compiled-code heap)
    from numba.core.runtime import _nrt_python, rtsys

    if not _nrt_python.memsys_stats_enabled():
        _nrt_python.memsys_enable_stats()  # same as NUMBA_NRT_STATS=1, switched on here
    # control: the counters see an allocating kernel (bevhil_rhs allocates dx and y)
    probe0 = rtsys.get_allocation_stats().alloc
    bevhil_rhs(0.0, pl.x, pl.c, pl.p, pl.gx, pl.gy)
    probe = rtsys.get_allocation_stats().alloc - probe0
    pl.reset()
    pl.command(ix.MODE_TORQUE, torque_nm=60.0)
    for _ in range(100):
        step()
    flt = [tracemalloc.Filter(False, tracemalloc.__file__)]

    def py_heap(m):
        gc.collect()
        tracemalloc.start()
        snap0 = tracemalloc.take_snapshot()
        for _ in range(m):
            step()
        snap1 = tracemalloc.take_snapshot()
        tracemalloc.stop()
        diff = snap1.filter_traces(flt).compare_to(snap0.filter_traces(flt), "lineno")
        return sum(d.size_diff for d in diff), sum(d.count_diff for d in diff), diff

    m = 10_000
    net_bytes, net_blocks, diff = py_heap(m)
    net_bytes2, _, _ = py_heap(2 * m)
    growth = (net_bytes2 - net_bytes) / m  # B per step; a constant offset cancels
    nrt0 = rtsys.get_allocation_stats()
    for _ in range(m):
        step()
    nrt1 = rtsys.get_allocation_stats()
    nrt_allocs = nrt1.alloc - nrt0.alloc
    nrt_frees = nrt1.free - nrt0.free
    # the same steps from compiled code: does the kernel allocate, or the call boundary?
    args = (pl.x, pl.u, pl.p, pl.gx, pl.gy, pl.c, pl.work, pl.y)
    _steps_in_numba(1, 0.0, 1e-3, pl.substeps, *args)
    a0 = rtsys.get_allocation_stats().alloc
    _steps_in_numba(1, 0.0, 1e-3, pl.substeps, *args)
    a1 = rtsys.get_allocation_stats().alloc
    _steps_in_numba(m, 0.0, 1e-3, pl.substeps, *args)
    a2 = rtsys.get_allocation_stats().alloc
    kernel_per_step = ((a2 - a1) - (a1 - a0)) / (m - 1)
    r = {"median_us": med, "p99_us": p99, "p999_us": p999, "batch_us": batch / 1e3,
         "timer_ns": float(np.median(t_over)), "n": n, "m": m, "net_bytes": net_bytes,
         "net_blocks": net_blocks, "growth": growth, "nrt_allocs": nrt_allocs,
         "nrt_frees": nrt_frees, "substeps": pl.substeps, "probe": probe,
         "boundary_allocs": a1 - a0, "kernel_per_step": kernel_per_step}
    r["py_ok"] = abs(growth) < 0.01
    r["nrt_ok"] = nrt_allocs == 0
    r["no_alloc"] = r["py_ok"] and r["nrt_ok"]
    print(f"(b) Plant(cfg, 1e-3).step() from Python ({pl.substeps} substep), {n} timed calls")
    print(f"    median {med:.2f} us, p99 {p99:.2f} us, p99.9 {p999:.2f} us "
          f"(timer itself {r['timer_ns']:.0f} ns; untimed loop {batch / 1e3:.2f} us/step)  "
          f"target median <= 3 us: {verdict(med <= 3.0)}")
    print(f"    Python heap (tracemalloc): net {net_bytes} B in {net_blocks} blocks after {m} "
          f"steps, {net_bytes2} B after {2 * m}: growth {growth:.4f} B/step  "
          f"{verdict(r['py_ok'])}")
    for d in diff[:3]:
        print(f"      {d}")
    print(f"    numba NRT heap: {nrt_allocs} allocs / {nrt_frees} frees over {m} steps "
          f"= {nrt_allocs / m:g} per step  {verdict(r['nrt_ok'])} (control: an allocating "
          f"kernel call counts {probe})")
    print(f"      from compiled code the same step allocates {kernel_per_step:g} per step; one "
          f"call from Python costs {a1 - a0} = one NRT MemInfo per array argument unboxed "
          f"(8 arrays), freed on return: the dispatcher's boundary, not the kernel")
    return r


# ---- (c) fresh process ---------------------------------------------------------------------

FIRST_STEP = (
    "from bevhil.config import load_config; from bevhil.sim.plant import Plant; "
    "Plant(load_config('configs/paper-2010.toml'), 1e-3).step()"
)

BREAKDOWN = (
    "import time; t0 = time.perf_counter()\n"
    "from bevhil.config import load_config; from bevhil.sim.plant import Plant\n"
    "t1 = time.perf_counter(); cfg = load_config('configs/paper-2010.toml')\n"
    "pl = Plant(cfg, 1e-3); t2 = time.perf_counter(); pl.step(); t3 = time.perf_counter()\n"
    "print(f'imports {t1 - t0:.2f} s, config + Plant() (prepare, dynamics from the cache) "
    "{t2 - t1:.2f} s, first step (plant_step from the cache) {t3 - t2:.2f} s')"
)


def _run_fresh(env) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", FIRST_STEP], cwd=ROOT, env=env, check=True)
    return time.perf_counter() - t0


def bench_startup(quick: bool) -> dict:
    env = dict(os.environ)
    env.pop("NUMBA_CACHE_DIR", None)
    env.pop("NUMBA_DISABLE_JIT", None)
    _run_fresh(env)  # make sure the cache is populated
    warm = min(_run_fresh(env) for _ in range(3))
    baseline = min(
        (lambda: (t0 := time.perf_counter(),
                  subprocess.run([sys.executable, "-c", "import numpy, numba"], cwd=ROOT,
                                 env=env, check=True),
                  time.perf_counter() - t0)[-1])() for _ in range(3))
    with tempfile.TemporaryDirectory(prefix="bevhil-numba-cold-") as d:
        env_cold = dict(env, NUMBA_CACHE_DIR=d)
        cold = _run_fresh(env_cold)
    split = subprocess.run([sys.executable, "-c", BREAKDOWN], cwd=ROOT, env=env, check=True,
                           capture_output=True, text=True).stdout.strip()
    r = {"warm": warm, "cold": cold, "import_numba": baseline, "split": split}
    print(f"(c) fresh process to first step: warm cache best of 3 {warm:.2f} s "
          f"(of which 'import numpy, numba' alone {baseline:.2f} s)  "
          f"target <= 1.5 s: {verdict(warm <= 1.5)}")
    print(f"    where a warm start goes (one more run): {split}")
    print(f"    cold (NUMBA_CACHE_DIR empty, everything compiled): {cold:.1f} s")
    return r


def summary(a, b, c, wall) -> None:
    cmd = "`.venv/bin/python bench/bench_plant.py`"
    load = os.getloadavg()
    print()
    print(f"## Plant benchmark ({time.strftime('%Y-%m-%d')})")
    print()
    print(f"Command: {cmd} (total {wall:.0f} s). {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, load average {load[0]:.2f} at the end; Python "
          f"{platform.python_version()}, numba {numba.__version__}, numpy {np.__version__}, "
          f"scipy {scipy.__version__}. Best-of timings; the machine was shared, so noisy.")
    print()
    print("| measure | result | target | |")
    print("|---|---|---|---|")
    print(f"| hill-up 30 s at 1 ms, `bevhil.simulate` (best of {a['n_bev']}) | "
          f"{a['bev_total'] * 1e3:.1f} ms ({a['rtf']:,.0f}x real time) | >= 5,000x real time "
          f"| {verdict(a['rtf'] >= 5000)} |")
    print(f"| solve_ivp RK45 1e-7, bevhil's njit RHS (best of {a['n_ivp']}) | "
          f"{a['ivp_jit']:.2f} s, bevhil {a['x_jit']:,.0f}x faster | >= 10x | "
          f"{verdict(a['x_jit'] >= 10)} |")
    print(f"| solve_ivp RK45 1e-7, pure-Python RHS (best of {a['n_ivp']}) | "
          f"{a['ivp_py']:.2f} s, bevhil {a['x_py']:,.0f}x faster | >= 10x | "
          f"{verdict(a['x_py'] >= 10)} |")
    print(f"| `Plant.step()` from Python, median / p99 ({b['n']} calls) | "
          f"{b['median_us']:.2f} / {b['p99_us']:.2f} us | <= 3 us median | "
          f"{verdict(b['median_us'] <= 3.0)} |")
    print(f"| Python-heap allocation per step (tracemalloc, {b['m']} vs {2 * b['m']} steps) | "
          f"{b['growth']:.4f} B/step | none | {verdict(b['py_ok'])} |")
    print(f"| numba NRT allocation per `Plant.step()` | {b['nrt_allocs'] / b['m']:g} malloc+free "
          f"(argument unboxing; {b['kernel_per_step']:g} inside the kernel) | none | "
          f"{verdict(b['nrt_ok'])} |")
    print(f"| fresh process to first step, warm cache (best of 3) | {c['warm']:.2f} s | "
          f"<= 1.5 s | {verdict(c['warm'] <= 1.5)} |")
    print(f"| same, cold cache (compile everything) | {c['cold']:.1f} s | (report) | |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    print(f"bevhil plant benchmark; load average {os.getloadavg()[0]:.2f} "
          f"on {os.cpu_count()} CPUs (shared machine: timings are best-of)")
    a = bench_offline(args.quick)
    b = bench_step(args.quick)
    c = bench_startup(args.quick)
    summary(a, b, c, time.perf_counter() - t0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
