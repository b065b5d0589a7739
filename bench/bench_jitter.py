"""Throughput of ``analyze_capture`` on a 1-million-frame capture (prints; asserts nothing).

Writes a candump -L ``.log`` (and a ``.blf``) with 1 000 000 frames of 60 cyclic
ids into a temporary directory, then times, in the same run:

* a loop over ``can.LogReader`` that does nothing with the frames (baseline);
* ``analyze_capture`` (own candump parser for .log, python-can for .blf).

Peak memory: tracemalloc's peak of Python allocations (numpy included) during a
separate, untimed run of the fast path, and the process's maxrss at the end.

Usage: ``.venv/bin/python bench/bench_jitter.py [--frames N] [--keep DIR]``
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
import tracemalloc
from pathlib import Path

import can
import numpy as np

from bevhil.reports.capture import analyze_capture


def write_log(path: Path, n: int) -> None:
    """candump -L text written directly (python-can's writer takes ~2 us a frame)."""
    rng = np.random.default_rng(1)
    periods = np.repeat([0.001, 0.005, 0.010, 0.020, 0.050, 0.100], 10)
    ids = np.arange(0x100, 0x100 + periods.size)
    per_s = (1.0 / periods).sum()
    duration = n / per_s
    ts_list, id_list = [], []
    for i, p in zip(ids, periods, strict=True):
        k = np.arange(int(duration / p) + 1)
        ts_list.append(k * p + rng.exponential(30e-6, k.size))
        id_list.append(np.full(k.size, i))
    ts = np.concatenate(ts_list)
    cid = np.concatenate(id_list)
    order = np.argsort(ts, kind="stable")[:n]
    ts, cid = 1_700_000_000.0 + ts[order], cid[order]
    with open(path, "w") as fh:
        for lo in range(0, n, 100_000):
            fh.write("".join(
                f"({t:.6f}) can0 {i:03X}#0011223344556677 R\n"
                for t, i in zip(ts[lo:lo + 100_000].tolist(), cid[lo:lo + 100_000].tolist())
            ))  # fmt: skip


def timed(label: str, n: int, fn, trace: bool = False):
    """Time ``fn``; with ``trace``, run it again under tracemalloc for its peak
    (tracemalloc slows Python allocation-heavy loops ~15x, so never while timing)."""
    t = time.perf_counter()
    out = fn()
    dt = time.perf_counter() - t
    extra = ""
    if trace:
        tracemalloc.start()
        fn()
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        extra = f"  peak traced {peak / 2**20:6.1f} MiB"
    print(f"{label:<46} {dt:7.2f} s  {n / dt / 1e6:6.2f} M frames/s{extra}")
    return out


def baseline(path: Path) -> int:
    n = 0
    with can.LogReader(path) as reader:
        for _ in reader:
            n += 1
    return n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1_000_000)
    ap.add_argument("--keep", type=Path, default=None, help="write captures here, keep them")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        d = args.keep or Path(tmp)
        d.mkdir(parents=True, exist_ok=True)
        log_path, blf_path = d / "bench.log", d / "bench.blf"
        t = time.perf_counter()
        write_log(log_path, args.frames)
        print(f"wrote {log_path.name}: {args.frames} frames, "
              f"{log_path.stat().st_size / 2**20:.1f} MiB in {time.perf_counter() - t:.1f} s")  # fmt: skip
        t = time.perf_counter()
        with can.Logger(str(blf_path)) as w, can.LogReader(log_path) as r:
            for msg in r:
                w.on_message_received(msg)
        print(f"wrote {blf_path.name}: {blf_path.stat().st_size / 2**20:.1f} MiB "
              f"in {time.perf_counter() - t:.1f} s")  # fmt: skip
        analyze_capture(log_path, chunk_frames=1000)  # compile / load numba caches first
        n = args.frames
        timed("baseline: empty loop over can.LogReader .log", n, lambda: baseline(log_path))
        r = timed("analyze_capture .log (bevhil candump parser)", n,
                  lambda: analyze_capture(log_path), trace=True)  # fmt: skip
        timed("analyze_capture .log (reader='python-can')", n,
              lambda: analyze_capture(log_path, reader="python-can"))  # fmt: skip
        timed("baseline: empty loop over can.LogReader .blf", n, lambda: baseline(blf_path))
        timed("analyze_capture .blf", n, lambda: analyze_capture(blf_path))
        assert r["frames"] == n
        print(f"{len(r['messages'])} messages; e.g. {r['messages'][0]['id_hex']}: "
              f"lateness p99 {r['messages'][0]['lateness_us']['p99']:.0f} us")  # fmt: skip
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"process maxrss {rss:.0f} MiB")


if __name__ == "__main__":
    main()
