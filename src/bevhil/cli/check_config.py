"""``bevhil check-config FILE``: validate a configuration and the DBC it names.

``bus.dbc`` is resolved relative to the config file's folder, then the current directory,
then the repository's ``dbc/`` folder (see :mod:`bevhil.canio.dbcpath`); the DBC is loaded
strictly and checked against the plant's signal map, and the loop rate is checked against
the DBC cycle times. Exit 0 with one ``OK`` line; exit 2 with one ``error:`` line.
"""

from __future__ import annotations

import argparse


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("check-config", help="validate a configuration and its DBC",
                       description=__doc__)
    p.add_argument("file", help="configuration TOML")
    return p


def run(args) -> int:
    from bevhil.canio.codec import Codec
    from bevhil.canio.dbc import load_and_check
    from bevhil.canio.dbcpath import resolve_dbc_path
    from bevhil.canio.tx import tx_schedule
    from bevhil.config import load_config

    cfg = load_config(args.file)
    path = resolve_dbc_path(cfg.bus.dbc, cfg.source)
    db, cycles = load_and_check(path)
    codec = Codec(db)
    sched = tx_schedule(codec, 1.0 / cfg.loop.rate_hz)
    print(f"OK: {args.file}: DBC {path} ({len(db.messages)} messages, "
          f"{len(sched)} status messages at {cfg.loop.rate_hz:g} Hz)")
    return 0
