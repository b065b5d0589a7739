"""Deadlines under bus fuzz (issue 7 §1): quiet vs fuzzed runs of the same length on
python-can's virtual bus (prints numbers; asserts nothing about time).

Each repetition runs the quiet loop (an ECU thread, valid MotorCommands every 10 ms) and
then the same with a fuzzer thread sending random frames (40 % on 0x100, 10 % on 0x180, the
rest any id; any length and data) at ``--rate`` frames/s. Prints per run: cycles, overruns,
skipped, overrun rate, wake lateness p50/p99/max and compute p99 from timing.bin, frames
received and the rejection counts; then the overrun difference fuzzed - quiet.

Usage: ``.venv/bin/python bench/bench_fuzz.py [--seconds 5] [--rate 2000] [--repeat 1]
[--seed N]``. The runs are the ones of tests/robustness/test_fuzz_realtime.py.
"""

from __future__ import annotations

import argparse
import importlib.util
import secrets
import tempfile
from pathlib import Path

import numpy as np

from bevhil.rt.timing import read_timing

_p = Path(__file__).resolve().parents[1] / "tests" / "robustness" / "test_fuzz_realtime.py"
_spec = importlib.util.spec_from_file_location("bevhil_fuzz_rt", _p)
rt = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(rt)


def summary(name: str, run_dir: Path, r: dict) -> dict:
    res = r["res"]
    _, t = read_timing(run_dir / "timing.bin")
    late, comp = t[:, 2] * 1e6, t[:, 3] * 1e6
    n = res.cycles + res.skipped
    out = {"cycles": res.cycles, "overruns": res.overruns, "skipped": res.skipped,
           "overrun_pct": 100.0 * res.overruns / max(n, 1),
           "late_p50_us": float(np.percentile(late, 50)),
           "late_p99_us": float(np.percentile(late, 99)), "late_max_us": float(late.max()),
           "compute_p99_us": float(np.percentile(comp, 99)), "rx": res.rx_frames,
           "fuzz_sent": r["fuzz_sent"], "dropped": r["meta"]["recording"]["dropped_frames"]}
    reasons = {k: v for k, v in res.command_reasons.items() if v}
    print(f"{name:6} " + " ".join(f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}"
                                  for k, v in out.items()) + f" reasons {reasons}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--rate", type=float, default=2000.0, help="fuzz frames/s")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--seed", type=int, default=None)
    a = ap.parse_args()
    seed = a.seed if a.seed is not None else secrets.randbits(32)
    print(f"bench_fuzz: seed {seed}, {a.seconds:g} s per run, fuzz {a.rate:g} frames/s")
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(a.repeat):
            q = summary("quiet", Path(tmp, f"q{i}"),
                        rt.one_run(Path(tmp, f"q{i}"), a.seconds, 0.0, seed + i))
            f = summary("fuzz", Path(tmp, f"f{i}"),
                        rt.one_run(Path(tmp, f"f{i}"), a.seconds, a.rate, seed + i))
            print(f"delta  overruns {f['overruns'] - q['overruns']:+d} "
                  f"({f['overrun_pct'] - q['overrun_pct']:+.2f} % of cycles), late p99 "
                  f"{f['late_p99_us'] - q['late_p99_us']:+.1f} us")


if __name__ == "__main__":
    main()
