"""Command-line entry point: ``bevhil <subcommand> ...``.

Each subcommand lives in its own module ``bevhil.cli.<name>`` that defines
``add_parser(subparsers)`` (returning the parser) and ``run(args) -> int``.
Errors derived from :class:`bevhil.errors.BevhilError` print one line
``error: ...`` and exit 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import signal
import sys

# Subcommand name -> module under bevhil.cli. Imported only when used.
SUBCOMMANDS = {
    "vcan-run": "vcan_run",
    "simulate": "simulate",
    "jitter": "jitter",
    "install-systemd": "install_systemd",
    "sweep": "sweep",
    "run": "run",
    "check-config": "check_config",
    "mapping": "mapping",
    "ecu": "ecu",
    "report": "report",
    "demo": "demo",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bevhil", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, modname in SUBCOMMANDS.items():
        mod = importlib.import_module(f"bevhil.cli.{modname}")
        p = mod.add_parser(sub)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    from bevhil.errors import BevhilError

    if argv is None and hasattr(signal, "SIGPIPE"):
        signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # `bevhil ... | head` ends quietly
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args._run(args) or 0)
    except BevhilError as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
