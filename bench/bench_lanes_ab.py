"""The lane tiles of the working tree against those of an earlier commit, in one process.

    .venv/bin/python bench/bench_lanes_ab.py [--base HEAD~1] [--n 64] [--reps 8]
        [--plant quasi-static --plant full]

For a change to ``sweep/lanes.py`` (or anything it compiles in) whose effect is a few
percent: on this shared VM the same kernel's speed moves by 30% from one run to the next,
so two separate bench runs cannot show it. Here ``git archive BASE src/bevhil`` is
unpacked into a temporary folder as a package named ``bevhil_base`` (its imports
rewritten), both are imported into this process, and the serial cycle kernel
(``lanes.cycle_serial``, the paper car on the "hard" cycle at 10 ms, ``--n``
configurations spread in mass and gear as in ``bench_sweep.py``) of each is called in
turn, ``--reps`` times.
Printed per plant: the least thread CPU time per simulation of each (time.thread_time_ns:
the time the thread ran, which excludes the time the hypervisor gave to someone else),
their ratio, and the largest relative difference of their raw cycle outputs. Compile time
is excluded (one call each first; the base compiles into its own cache folder). Asserts
nothing about time.
"""

from __future__ import annotations

import argparse
import importlib
import io
import os
import re
import subprocess
import sys
import tarfile
import tempfile
import time

import numpy as np

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, os.path.join(ROOT, "src"))

from bench_sweep import configs  # noqa: E402  (the same spread of the paper car)

from bevhil.config import load_config  # noqa: E402


def unpack_base(rev: str, dest: str) -> str:
    """``src/bevhil`` at ``rev`` as package ``bevhil_base`` under ``dest``; its commit."""
    commit = subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", rev], check=True,
                            capture_output=True, text=True).stdout.strip()
    tar = subprocess.run(["git", "-C", ROOT, "archive", commit, "src/bevhil"], check=True,
                         capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(tar)) as tf:
        tf.extractall(dest, filter="data")
    pkg = os.path.join(dest, "bevhil_base")
    os.rename(os.path.join(dest, "src", "bevhil"), pkg)
    pat = re.compile(r"\b(from|import) bevhil\b")
    for folder, _, files in os.walk(pkg):
        for name in files:
            if name.endswith(".py"):
                path = os.path.join(folder, name)
                with open(path) as f:
                    text = f.read()
                with open(path, "w") as f:
                    f.write(pat.sub(r"\1 bevhil_base", text))
    return commit


def kernel_call(pkg: str, cfgs, plant: str):
    """(cycle_serial, its arguments, the output array) of package ``pkg``."""
    lanes = importlib.import_module(pkg + ".sweep.lanes")
    bk = importlib.import_module(pkg + ".sweep.batch")
    met = importlib.import_module(pkg + ".sweep.metrics")
    b = met.prepare_batch(cfgs, met.MetricOptions(cycle="hard", step_s=0.01, plant=plant))
    cy = np.zeros((b.n, bk.NCY))
    args = (b.X0, b.P, b.G, b.BLEND, int(b.NSUB[0]), b.cycle.grade_x, b.cycle.grade_rad,
            b.cycle.t, b.cycle.v, b.h, b.nsteps, b.drv_every, bool(b.qs), cy)
    lanes.cycle_serial(*args)  # compile or load from the cache
    return lanes.cycle_serial, args, cy


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="HEAD", help="the commit to compare with")
    ap.add_argument("--n", type=int, default=64, help="configurations per call")
    ap.add_argument("--reps", type=int, default=8, help="calls of each, alternating")
    ap.add_argument("--plant", action="append", choices=("quasi-static", "full"))
    a = ap.parse_args()
    cfgs = configs(load_config(os.path.join(ROOT, "configs", "paper-2010.toml")), a.n)
    with tempfile.TemporaryDirectory() as tmp:
        commit = unpack_base(a.base, tmp)
        sys.path.insert(0, tmp)
        head = subprocess.run(["git", "-C", ROOT, "describe", "--always", "--dirty"],
                              capture_output=True, text=True).stdout.strip()
        print(f"base {commit} (bevhil_base) against the working tree {head}; "
              f"{a.n} configurations, {a.reps} calls each, serial, thread CPU time")
        for plant in a.plant or ["quasi-static", "full"]:
            runs = {k: kernel_call(pkg, cfgs, plant)
                    for k, pkg in (("base", "bevhil_base"), ("new", "bevhil"))}
            best = dict.fromkeys(runs, float("inf"))
            for _ in range(a.reps):
                for k, (fn, args, _) in runs.items():
                    t0 = time.thread_time_ns()
                    fn(*args)
                    best[k] = min(best[k], (time.thread_time_ns() - t0) / a.n / 1e3)
            cb, cn = runs["base"][2], runs["new"][2]
            dev = float(np.nanmax(np.abs(cb - cn) / np.maximum(np.abs(cb), 1e-9)))
            print(f"  {plant:13s} base {best['base']:9.2f} us/sim   new {best['new']:9.2f} "
                  f"us/sim   new/base {best['new'] / best['base']:.3f}   "
                  f"max rel. difference {dev:.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
