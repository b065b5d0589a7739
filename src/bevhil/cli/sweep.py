"""``bevhil sweep SPEC.toml``: metrics over a grid or random sample of configurations.

Writes ``results.csv`` (and ``results.parquet`` when pyarrow is installed) and
``pareto.png`` (acceleration time against range, Pareto front marked) into ``--out``.
Runs in this process (numba prange over each chunk) unless ``--dask`` (a LocalCluster) or
``--scheduler tcp://HOST:8786`` (an existing Dask cluster). Progress goes to stderr: a bar
on a terminal, plain lines otherwise.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    p = sub.add_parser("sweep", help="powertrain matching: metrics over many configurations",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("spec", metavar="SPEC", help="sweep spec TOML, or sweep-example (the shipped "
                   "one: bevhil config show sweep-example)")
    p.add_argument("--out", default="sweep-out", metavar="DIR",
                   help="output folder to write (default sweep-out)")
    p.add_argument("--dask", action="store_true", help="run on a Dask LocalCluster")
    p.add_argument("--scheduler", default=None, metavar="ADDR",
                   help="run on the Dask cluster at ADDR, e.g. tcp://HOST:8786")
    p.add_argument("--workers", type=int, default=None,
                   help="LocalCluster worker processes (default: one per core)")
    p.add_argument("--no-plot", action="store_true", help="skip the figure")
    return p


def run(args: argparse.Namespace) -> int:
    from bevhil.errors import ConfigError
    from bevhil.sweep.runner import Progress, run_local
    from bevhil.sweep.spec import load_spec

    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers: expected a number of worker processes >= 1, but got "
                          f"{args.workers}")
    if Path(args.out).exists() and not Path(args.out).is_dir():
        raise ConfigError(f"--out {args.out}: expected an output folder, but got a file")
    from bevhil.config.shipped import SPEC_NAMES, resolve_config_path

    spec = load_spec(resolve_config_path(args.spec, SPEC_NAMES, "sweep spec"))
    n = spec.size
    opt = spec.options()
    print(f"sweep: {n} configurations ({spec.sweep.sample}) of {spec.base.source}, "
          f"cycle {opt.cycle!r}, {opt.plant} plant, step {opt.step_s * 1e3:g} ms, "
          f"chunks of {spec.sweep.chunk_size}")
    progress = Progress(n)
    t0 = time.perf_counter()
    if args.dask or args.scheduler:
        from bevhil.sweep.dask_runner import run_dask

        res = run_dask(spec, scheduler=args.scheduler, n_workers=args.workers,
                       progress=progress)
    else:
        res = run_local(spec, progress=progress)
    wall = time.perf_counter() - t0
    out = Path(args.out)
    csv_path = res.write_csv(out / "results.csv")
    pq_path = res.write_parquet(out / "results.parquet")
    print(f"{n} configurations in {wall:.2f} s ({n / wall:.0f}/s) -> {csv_path}"
          + (f", {pq_path}" if pq_path else " (no pyarrow: no Parquet)"))
    if spec.metrics.plot and not args.no_plot:
        from bevhil.config import Config
        from bevhil.sweep.metrics import metrics_for
        from bevhil.sweep.pareto import plot_pareto

        paper = metrics_for(Config(), opt)  # the paper's car, marked on the figure
        fig = plot_pareto(res, out / "pareto.png",
                          title=f"{Path(args.spec).name}: cycle {opt.cycle}", reference=paper)
        print(f"figure -> {fig}")
    bad = int((~res["cycle_completed"]).sum())
    if bad:
        print(f"WARNING: {bad} configuration(s) stopped early on the cycle (non-finite state)",
              file=sys.stderr)
    return 0
