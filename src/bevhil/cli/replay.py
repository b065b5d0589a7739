"""``bevhil replay RUN_DIR``: a recorded run re-simulated offline, bit for bit.

The node and the plant run from the run's replay record (RUN_DIR/replay: every frame
the node consumed with its cycle, each cycle's wake time, skipped deadlines and
lateness, the failed sends, the config, mapping and DBC copies; docs/replay.md), as fast
as the machine goes. The replayed trace and the frames the plant sent are compared with
the recorded ones bit for bit: "identical", or the first divergence (time, cycle,
signal, both values) and exit 1. --config runs the same commands against another plant
(a what-if: a weaker pack, another gear) and draws both runs in fig.png.

Writes into --out (new or empty; default RUN_DIR/replays/<UTC time>): trace.csv,
trace.bin (float64), the CAN log of what the plant sent, replay.json (the comparison,
the speed) and fig.png for a what-if. From Python: bevhil.replay.open(RUN_DIR) yields
the cycles one by one.
"""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    p = sub.add_parser("replay", help="re-simulate a recorded run offline, bit for bit",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run folder recorded by bevhil run")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="folder for the replay's files, new or empty "
                        "(default: RUN_DIR/replays/<UTC time>)")
    p.add_argument("--config", default=None, metavar="TOML",
                   help="replay against this config instead of the recorded one (what-if; "
                        "draws fig.png)")
    p.add_argument("--can-log", default="can.blf", metavar="NAME",
                   help="name of the CAN log of what the plant sent (suffix picks the format)")
    return p


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from bevhil.replay.engine import run_replay
    from bevhil.rundir import check_can_log, new_run_dir

    check_can_log(args.can_log, "--can-log")
    run_dir = Path(args.run_dir)
    out = Path(args.out) if args.out else None
    if out is None:
        from bevhil.replay.load import load_record

        load_record(run_dir)  # a run without a record: its one-line error, no folder made
        out = new_run_dir(run_dir / "replays", what="--out")
    rp, res, cmp = run_replay(run_dir, out=out, config=args.config, can_log=args.can_log)
    print(f"replayed {run_dir}: {res.cycles} cycles ({res.run_s:.3f} s of run) in "
          f"{res.wall_s:.3f} s: {res.speed:.0f}x real time")
    for note in cmp.notes:
        print(f"note: {note}")
    rows, frames = cmp.trace_rows[1], cmp.frames[1]
    if cmp.identical:
        print(f"identical: {rows} trace rows and {frames} frames sent, bit for bit")
    else:
        assert cmp.divergence is not None  # not identical: there is a first difference
        if rp.what_if:
            print(f"what-if: differs from the recorded run from here on: {cmp.divergence.text()}")
        else:
            print(f"DIVERGED: {cmp.divergence.text()}")
    print(f"out: {out}")
    return 0 if cmp.identical or rp.what_if else 1
