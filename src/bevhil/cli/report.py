"""``bevhil report RUN_DIR``: timing-jitter report (JSON, PNG, HTML) of a recorded run."""

from __future__ import annotations

import argparse


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("report", help="timing-jitter report of a recorded run",
                       description=__doc__)
    p.add_argument("run_dir", metavar="RUN_DIR")
    p.add_argument("--dbc", default=None, help="DBC for message names (default: the run's)")
    return p


def run(args) -> int:
    from bevhil.reports.runreport import write_report

    out = write_report(args.run_dir, args.dbc)
    import json

    rep = json.loads(out["json"].read_text())
    lat = rep["loop"]["lateness_us"]
    print(f"{rep['loop']['cycles']} cycles; lateness p50 {lat['p50']} us, p99 {lat['p99']} us, "
          f"max {lat['max']} us; misses {rep['loop']['deadline_misses']['count']}")
    for kind in ("json", "png", "html"):
        print(f"{kind}: {out[kind]}")
    return 0
