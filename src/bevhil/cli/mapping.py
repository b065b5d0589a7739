"""``bevhil mapping DBC``: print a starter mapping of the plant's inputs and outputs onto DBC.

Every message with a cycle time becomes a tx message; signals are bound to the plant
output their name and unit suggest, or sent as constants. Review every ``# guess``
(docs/mapping.md), then ``bevhil check-config`` a config whose ``[bus] mapping`` names it.
"""

from __future__ import annotations

import argparse
import sys


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    p = sub.add_parser("mapping", help="print a starter mapping for a DBC", description=__doc__)
    p.add_argument("dbc", help="the ECU's DBC file")
    p.add_argument("--command", metavar="MESSAGE", help="the message that commands the plant "
                   "(default: the first with a torque-request-like signal)")
    p.add_argument("--control", metavar="MESSAGE", help="a PlantControl-like message (optional)")
    p.add_argument("--tx", metavar="MESSAGE", action="append", help="a message the plant sends "
                   "(repeat; default: every message with a cycle time)")
    p.add_argument("-o", "--out", "--output", dest="output", metavar="FILE",
                   help="write the mapping to FILE instead of stdout")
    return p


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from bevhil.canio.dbc import load_dbc
    from bevhil.errors import ConfigError
    from bevhil.node.mapping import load_mapping
    from bevhil.node.starter import starter_mapping

    db = load_dbc(args.dbc)
    text = starter_mapping(db, args.dbc, args.command, args.control, args.tx)
    if args.output:
        out = Path(args.output)
        try:
            rel = Path(args.dbc).resolve().relative_to(out.resolve().parent)
        except ValueError:
            rel = Path(args.dbc).resolve()
        text = text.replace(f'dbc = "{args.dbc}"', f'dbc = "{rel}"', 1)
        try:
            out.write_text(text + "\n")
        except OSError as exc:
            raise ConfigError(f"{out}: expected a writable file, but got {exc.strerror}") from None
        load_mapping(out)  # what was written must load
        print(f"wrote {out}", file=sys.stderr)
    else:
        sys.stdout.write(text + "\n")
    return 0
