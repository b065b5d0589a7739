"""``bevhil config list|show NAME``: the configurations shipped with bevhil.

bevhil ships its configs with the package, so every command's ``--config`` takes a name
as well as a file: ``bevhil simulate --config bev-realistic``. ``bevhil config show NAME``
prints one (every key, with its comments) to start your own from:
``bevhil config show bev-realistic > bench.toml``. A file of that name in the current
folder wins over the shipped one.
"""

from __future__ import annotations

import argparse
import sys


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    from bevhil.config.shipped import CONFIG_NAMES, SPEC_NAMES

    p = sub.add_parser("config", help="list or print the configurations shipped with bevhil",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    action = p.add_subparsers(dest="action", metavar="ACTION",
                              help="list: the shipped names; show NAME: print one")
    action.required = True
    action.add_parser("list", help="the shipped configs and sweep specs, one a line",
                      description="The shipped configs and sweep specs: name, what it is.")
    show = action.add_parser("show", help="print a shipped config (TOML) to stdout",
                             description="Print a shipped config or sweep spec (TOML).")
    show.add_argument("name", metavar="NAME",
                      help=f"one of {', '.join(CONFIG_NAMES + SPEC_NAMES)}")
    show.add_argument("-o", "--out", metavar="FILE", default=None,
                      help="write it to FILE (a new file) instead of stdout")
    return p


def run(args: argparse.Namespace) -> int:
    from bevhil.config.shipped import CONFIG_NAMES, SPEC_NAMES, describe, shipped_path
    from bevhil.errors import ConfigError

    names = CONFIG_NAMES + SPEC_NAMES
    if args.action == "list":
        width = max(map(len, names))
        for n in names:
            kind = "config" if n in CONFIG_NAMES else "sweep spec"
            print(f"{n:<{width}}  {kind:<10}  {describe(n)}")
        return 0
    path = shipped_path(args.name)
    if path is None:
        raise ConfigError(f"config show {args.name}: expected one of the shipped configs "
                          f"({', '.join(names)}), but got {args.name!r}")
    text = path.read_text(encoding="utf-8")
    if args.out is None:
        sys.stdout.write(text)
        return 0
    from pathlib import Path

    from bevhil.cli import check_output_path

    out = check_output_path("--out", args.out, (".toml",))
    if out.exists():
        raise ConfigError(f"--out {out}: expected a new file (your own config is never "
                          f"overwritten), but it exists")
    try:
        Path(out).write_text(text, encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"--out {out}: expected a writable file path, but got "
                          f"{exc.strerror or exc}") from None
    print(f"wrote {out} (from {path.name})", file=sys.stderr)
    return 0
