"""Replay speed against real time (issue 21). Prints numbers; asserts only bit-exactness.

    .venv/bin/python bench/bench_replay.py [--seconds 60] [--repeat 5]

1. Records a run of the real loop (python-can path, manual clock, so the recording takes
   seconds, not ``--seconds``): a MotorCommand every 10 ms with a slowly rising torque,
   a 300 ms silence (command timeout), PlantControl SetGrade, two overruns with skipped
   deadlines; 1 kHz, trace at 100 Hz, the replay record on.
2. Replays it (``Replay.run``: compiled chunks) ``--repeat`` times; best and median wall
   time, times real time; checks the replay is identical to the record, bit for bit.
3. Steps it from Python (``for state in bevhil.replay.open(run)``), once.
4. Baseline in the same run: ``bevhil.simulate`` of the paper's hill-up at 1 ms steps
   (30 s of plant time; best of ``--repeat``), scaled to the same plant time.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

import bevhil  # noqa: E402
from bevhil.replay.compare import compare_run  # noqa: E402
from bevhil.replay.engine import Replay  # noqa: E402


def record(run_dir: Path, seconds: float) -> float:
    from tests.replay.test_replay_host import record_manual

    t = time.perf_counter()
    record_manual(run_dir, seconds=seconds)
    return time.perf_counter() - t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="length of the recorded run, s")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    print(f"# bench_replay: {platform.node()} {platform.machine()}, python "
          f"{platform.python_version()}, bevhil {bevhil.__version__}")
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        rec_s = record(run, args.seconds)
        print(f"recorded {args.seconds:g} s of run (manual clock) in {rec_s:.2f} s")
        Replay(run).run()  # compile or load the cached kernels
        walls, res = [], None
        for _ in range(args.repeat):
            rp = Replay(run)
            res = rp.run()
            walls.append(res.wall_s)
        cmp = compare_run(rp, res)
        assert cmp.identical, cmp.divergence.text()
        best, med = min(walls), statistics.median(walls)
        print(f"replay (compiled chunks): {res.cycles} cycles, {res.run_s:.1f} s of run: best "
              f"{best * 1e3:.1f} ms, median {med * 1e3:.1f} ms -> {res.run_s / best:,.0f}x real "
              f"time (median {res.run_s / med:,.0f}x); {best / res.cycles * 1e6:.2f} us per "
              f"cycle; identical: {cmp.identical} ({cmp.trace_rows[1]} trace rows, "
              f"{cmp.frames[1]} frames)")
        t = time.perf_counter()
        rp2 = Replay(run)
        set_up = time.perf_counter() - t
        t = time.perf_counter()
        n = sum(1 for _ in rp2)
        step_s = time.perf_counter() - t
        same = np.array_equal(rp2.plant.buf.view(np.uint64), rp.plant.buf.view(np.uint64))
        print(f"replay stepped from Python (bevhil.replay.open): {n} cycles in {step_s:.2f} s "
              f"-> {res.run_s / step_s:,.0f}x real time; {step_s / n * 1e6:.1f} us per cycle; "
              f"final state identical to the compiled replay: {same}")
        print(f"set-up of a replay (record read, node and plant built, warm-up): "
              f"{set_up * 1e3:.0f} ms")
    bevhil.simulate(None, "hill-up", step_s=1e-3)
    sims = []
    for _ in range(args.repeat):
        t = time.perf_counter()
        tr = bevhil.simulate(None, "hill-up", step_s=1e-3)
        sims.append(time.perf_counter() - t)
    sim_s = float(tr["t_s"][-1])
    b = min(sims)
    print(f"baseline bevhil.simulate hill-up, 1 ms steps: {sim_s:.1f} s of plant time in "
          f"{b * 1e3:.1f} ms -> {sim_s / b:,.0f}x real time; {b / (sim_s * 1e3) * 1e6:.2f} us "
          f"per step")
    print(f"replay / simulate time per plant second: {(best / res.run_s) / (b / sim_s):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
