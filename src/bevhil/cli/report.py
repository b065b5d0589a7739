"""``bevhil report RUN_DIR``: timing-jitter report (JSON, PNG, HTML) of a recorded run.

The run is read through :mod:`bevhil.rundir` (any CAN log format, MF4 included, read once).
A recording that lost anything is said first, one ``LOSS`` line per loss (file, count,
why), and at the top of report.html.
"""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    p = sub.add_parser("report", help="timing-jitter report of a recorded run",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run folder (or its parent's latest)")
    p.add_argument("--dbc", default=None, help="DBC for message names (default: the run's)")
    p.add_argument("--json", metavar="PATH", default=None,
                   help="also write the report (schema bevhil.report/2, as report.json) to "
                        "PATH; '-': only the JSON, on stdout")
    return p


def loss_lines(rec: dict) -> list[str]:
    """The ``LOSS`` lines of a report's ``recording`` part (none if nothing was lost)."""
    if not rec.get("loss"):
        return []
    out = [f"LOSS: the recording is incomplete (state {rec.get('state')}); "
           f"see report.html"]
    for e in rec.get("losses") or []:
        if e.get("kind") != "loss":
            continue
        unit = {"frames": "frames", "trace": "rows", "timing": "rows",
                "events": "lines"}.get(e.get("stream"), "records")
        count = f"{e['count']} {unit}" if e.get("count") is not None else f"{unit}: unknown"
        out.append(f"LOSS: {e.get('file') or 'run'}: {count}: {e.get('reason')}")
    return out


def run(args: argparse.Namespace) -> int:
    import json
    import sys

    from bevhil.cli import check_input_file, check_output_path
    from bevhil.reports.runreport import write_report

    check_input_file("--dbc", args.dbc, "DBC file")  # not silently the run's own DBC
    if args.json and args.json != "-":
        check_output_path("--json", args.json)
    out = write_report(args.run_dir, args.dbc)
    text = out["json"].read_text(encoding="utf-8")
    rep = json.loads(text)
    if args.json == "-":  # the JSON alone on stdout, for a pipe; a loss is still said
        for line in loss_lines(rep.get("recording") or {}):
            print(line, file=sys.stderr)
        sys.stdout.write(text if text.endswith("\n") else text + "\n")
        return 0
    if args.json:
        from bevhil.cli.check_config import write_json

        write_json("--json", args.json, text)
    for line in loss_lines(rep.get("recording") or {}):
        print(line)
    lat = rep["loop"]["lateness_us"]
    print(f"{rep['loop']['cycles']} cycles; lateness p50 {lat['p50']} us, p99 {lat['p99']} us, "
          f"max {lat['max']} us; misses {rep['loop']['deadline_misses']['count']}")
    faults = rep.get("faults") or []
    if faults:
        print(f"{len(faults)} faults injected:")
    for f in faults:
        on = "-" if f["applied_s"] is None else f"{f['applied_s']:.3f}"
        off = "-" if f["ended_s"] is None else f"{f['ended_s']:.3f}"
        params = ", ".join(f"{k}={v}" for k, v in f["params"].items())
        print(f"  {f['id']:3d} {f['kind']} {f['target']}{f' ({params})' if params else ''}: "
              f"{on} s .. {off} s, {f['end'] or 'active at the end'}")
    for kind in ("json", "png", "html"):
        print(f"{kind}: {out[kind]}")
    return 0
