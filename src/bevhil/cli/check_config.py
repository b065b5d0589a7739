"""``bevhil check-config FILE``: validate a configuration, its mapping and the DBC.

With ``bus.mapping`` the mapping file (relative to the config file's folder, else the
current directory) is checked against the DBC its ``dbc`` key names: unknown messages or
signals, a unit that does not fit the quantity, constants, value tables and SNA values the
signal cannot carry, counter and checksum placement and scheme, a signal bound twice, a
message both received and sent, cycle times against the loop rate. Without it, ``bus.dbc``
is resolved relative to the config file's folder, then the current directory, then the
repository's ``dbc/`` folder (see :mod:`bevhil.canio.dbcpath`), loaded strictly, checked
against the plant's signal map and bevhil's own mapping. Exit 0 with one ``OK`` line; exit
2 with one ``error:`` line.
"""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    p = sub.add_parser("check-config", help="validate a configuration and its DBC",
                       description=__doc__)
    p.add_argument("file", metavar="CONFIG",
                   help="configuration TOML, or the name of a shipped one (bevhil config list)")
    p.add_argument("--json", metavar="PATH", default=None,
                   help="also write what was checked as JSON to PATH; '-': only the JSON, "
                        "on stdout")
    return p


def run(args: argparse.Namespace) -> int:
    from bevhil.cli import naming_config
    from bevhil.config import load_config
    from bevhil.node.mapping import mapping_for
    from bevhil.node.tables import build_tables

    if args.json and args.json != "-":
        from bevhil.cli import check_output_path

        check_output_path("--json", args.json)
    cfg = load_config(args.file)
    with naming_config(cfg):  # a DBC or mapping error names the config that led to it
        mapping = mapping_for(cfg)
        tables = build_tables(mapping, 1.0 / cfg.loop.rate_hz)
    ntx = len(tables.schedule())
    rx = ", ".join(m.name for m in (mapping.command, mapping.control) if m is not None)
    if args.json:
        import json
        import sys

        doc = {"ok": True, "config": str(cfg.source), "mapping": str(mapping.source),
               "dbc": str(mapping.dbc_path),
               "receives": [m.name for m in (mapping.command, mapping.control) if m is not None],
               "status_messages": ntx, "rate_hz": cfg.loop.rate_hz,
               "buses": list(tables.bus_names)}
        text = json.dumps(doc, indent=2) + "\n"
        if args.json == "-":
            sys.stdout.write(text)
            return 0
        write_json("--json", args.json, text)
    shown = args.file if str(cfg.source) == str(args.file) else f"{args.file} ({cfg.source})"
    print(f"OK: {shown}: mapping {mapping.source}, DBC {mapping.dbc_path} (receives {rx}; "
          f"{ntx} status messages at {cfg.loop.rate_hz:g} Hz on {', '.join(tables.bus_names)})")
    return 0


def write_json(flag: str, path: str, text: str) -> None:
    from bevhil.cli import check_output_path
    from bevhil.errors import ConfigError

    out = check_output_path(flag, path)
    try:
        out.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{flag} {out}: expected a writable file path, but got "
                          f"{exc.strerror or exc}") from None
