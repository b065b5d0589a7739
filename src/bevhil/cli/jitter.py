"""``bevhil jitter CAPTURE``: period, gap and lateness statistics of a CAN capture."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from bevhil.errors import ConfigError

log = logging.getLogger(__name__)


def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "jitter",
        help="per-message period, gap and lateness statistics of a CAN capture",
        description=(
            "Period statistics per CAN message of a capture python-can reads "
            "(candump -L .log, .asc, .blf, .csv, .trc, ...) or of an ASAM MDF4 bus log "
            "(.mf4, e.g. a bevhil run's can.mf4; read by columns with asammdf). Nominal "
            "periods come from the DBC's GenMsgCycleTime, else the median of a message's "
            "first periods."
        ),
    )
    p.add_argument("capture", metavar="CAPTURE", help="CAN log file (.mf4 included)")
    p.add_argument("--dbc", metavar="DBC", default=None, help="DBC for names and cycle times")
    p.add_argument(
        "--id",
        dest="ids",
        metavar="NAME_OR_ID",
        action="append",
        default=None,
        help="only this message: DBC name, 0x123 or decimal (repeatable)",
    )
    p.add_argument("--json", metavar="PATH", default=None,
                   help="also write the result as JSON to PATH; '-': only the JSON, on stdout")
    return p


def run(args: argparse.Namespace) -> int:
    from bevhil.cli import check_input_file, check_output_path
    from bevhil.reports.capture import analyze_capture, format_table

    check_input_file("--dbc", args.dbc, "DBC file")
    if args.json and args.json != "-":  # before reading a capture of a million frames
        check_output_path("--json", args.json)
    result = analyze_capture(args.capture, dbc_path=args.dbc, ids=args.ids)
    if args.json == "-":  # the JSON alone on stdout, for a pipe
        sys.stdout.write(json.dumps(result, indent=2) + "\n")
        return 0
    if args.json:
        out = Path(args.json)
        try:
            out.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
        except OSError as exc:
            raise ConfigError(
                f"--json {out}: expected a writable file path, but got {exc.strerror}"
            ) from exc
        log.info("wrote %s", out)
    sys.stdout.write(format_table(result))
    return 0
