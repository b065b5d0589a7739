"""Command-line entry point: ``bevhil <subcommand> ...``.

Each subcommand lives in its own module ``bevhil.cli.<name>`` that defines
``add_parser(subparsers)`` (returning the parser) and ``run(args) -> int``.
Errors derived from :class:`bevhil.errors.BevhilError` print one line
``error: ...`` and exit 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import math
import os
import re
import signal
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # annotations only: the CLI imports its work on use
    from bevhil.config import Config

# Subcommand name -> module under bevhil.cli. Imported only when used. In the order of the
# help page: the first command, the plant offline and live, its checks, the reports, tools.
SUBCOMMANDS = {
    "demo": "demo",
    "simulate": "simulate",
    "run": "run",
    "ecu": "ecu",
    "fault": "fault",
    "check-config": "check_config",
    "config": "config",
    "mapping": "mapping",
    "report": "report",
    "replay": "replay",
    "jitter": "jitter",
    "sweep": "sweep",
    "fmu": "fmu",
    "install-systemd": "install_systemd",
    "vcan-run": "vcan_run",
    "completion": "completion",
}

_ROLE = re.compile(r":(?:mod|func|class|data|meth|attr|obj|exc):`~?([^`]+)`")


def plain(text: str | None) -> str | None:
    """Help text without reStructuredText markup: ``x``, `x` and :mod:`x` -> x."""
    if not text:
        return text
    return _ROLE.sub(r"\1", text).replace("``", "").replace("`", "")


# --------------------------------------------------------------------------- argument checks
# Semantic checks of option values, shared by the subcommands: each raises ConfigError with
# the one line ``<flag>: expected X, but got Y`` that main() prints as ``error: ...`` (exit 2).


def check_positive(flag: str, value: float | None, unit: str = "s") -> None:
    """``value`` (None: not given) must be a finite number > 0."""
    from bevhil.errors import ConfigError

    if value is not None and not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{flag}: expected a number > 0 ({unit}), but got {value:g}")


def check_output_path(flag: str, path: str | os.PathLike, suffixes: tuple[str, ...] = ()) -> Path:
    """``path`` must be a file that can be written (its folder is created), with one of
    ``suffixes`` when given. Checked before any work, so a long run does not end in a
    traceback."""
    from bevhil.errors import ConfigError

    out = Path(path)
    if suffixes and out.suffix.lower() not in suffixes:
        raise ConfigError(f"{flag} {out}: expected a file ending in {', '.join(suffixes)}, "
                          f"but got {out.suffix or 'no suffix'!r}")
    if out.is_dir():
        raise ConfigError(f"{flag} {out}: expected a writable file path, but got a directory")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{flag} {out}: expected a writable file path, but got "
                          f"{exc.strerror or exc}") from None
    if not os.access(out.parent, os.W_OK) or (out.exists() and not os.access(out, os.W_OK)):
        raise ConfigError(f"{flag} {out}: expected a writable file path, but got permission "
                          f"denied")
    return out


def check_input_file(flag: str, path: str | os.PathLike | None, kind: str) -> None:
    """``path`` (None: not given) must be an existing, readable file."""
    from bevhil.errors import ConfigError

    if path is None:
        return
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"{flag} {p}: expected an existing {kind}, but got no such file")
    if not p.is_file():
        raise ConfigError(f"{flag} {p}: expected an existing {kind}, but got a directory")
    if not os.access(p, os.R_OK):
        raise ConfigError(f"{flag} {p}: expected a readable {kind}, but got permission denied")


def state_name(name: str) -> str:
    """A plant state as the DBC spells it: ``SAFE_STATE`` (the enum's name) -> ``SafeState``."""
    return "".join(part.capitalize() for part in str(name).split("_"))


@contextlib.contextmanager
def naming_config(cfg: Config, key: str | None = None) -> Iterator[None]:
    """Re-raise a DBC or config error met while using ``cfg`` (its DBC, its mapping) with
    the config file named at the end: ``<the error> (bus.dbc of <config>)``, or ``(in
    <config>)`` when the error names its key already. At the end, so the line still starts
    with the thing that is wrong (the DBC file, the key), as ``bevhil run`` prints it."""
    from bevhil.errors import ConfigError, DbcError

    source = getattr(cfg, "source", None)
    if key is None:
        key = "bus.mapping" if getattr(cfg.bus, "mapping", None) else "bus.dbc"
    try:
        yield
    except (ConfigError, DbcError) as exc:
        text = str(exc)
        if not source or source.startswith("<") or source in text:
            raise
        named = re.match(r"[a-z_]+\.[a-z0-9_]+: ", text)  # loop.rate_hz: ..., bus.dbc: ...
        raise type(exc)(f"{text} ({'in' if named else key + ' of'} {source})") from exc


def _version() -> str:
    from bevhil import __version__

    return f"bevhil {__version__}"


def _add_log_flags(p: argparse.ArgumentParser, dest_prefix: str = "") -> None:
    """-v/-q on the main parser and, counted apart, after a subcommand (unless it has its own)."""
    have = p._option_string_actions
    if "-v" not in have:
        p.add_argument("-v", "--verbose", dest=f"{dest_prefix}verbose", action="count",
                       default=0, help="more log output (-vv: debug)")
    if "-q" not in have:
        p.add_argument("-q", "--quiet", dest=f"{dest_prefix}quiet", action="count", default=0,
                       help="less log output (errors only)")


def build_parser() -> argparse.ArgumentParser:
    import bevhil

    parser = argparse.ArgumentParser(
        prog="bevhil", description=plain(bevhil.__doc__.splitlines()[0]),
        epilog="bevhil COMMAND -h shows a command's options. Errors print one line "
               "'error: ...' and exit 2.")
    parser.add_argument("--version", action="version", version=_version(),
                        help="print the version and exit")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    _add_log_flags(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for modname in SUBCOMMANDS.values():
        mod = importlib.import_module(f"bevhil.cli.{modname}")
        p = mod.add_parser(sub)
        p.set_defaults(_run=mod.run)
        _add_log_flags(p, "sub_")
        p.description, p.epilog = plain(p.description), plain(p.epilog)
        for action in p._actions:
            action.help = plain(action.help)
    for choice in sub._choices_actions:  # the one-line help of each subcommand
        choice.help = plain(choice.help)
    return parser


def log_level(args: argparse.Namespace) -> int:
    """-v/-q before and after the subcommand, added up: WARNING by default."""
    more = int(getattr(args, "verbose", 0) or 0) + int(getattr(args, "sub_verbose", 0) or 0)
    less = int(getattr(args, "quiet", 0) or 0) + int(getattr(args, "sub_quiet", 0) or 0)
    return max(logging.DEBUG, min(logging.CRITICAL, logging.WARNING - 10 * more + 10 * less))


def main(argv: list[str] | None = None) -> int:
    from bevhil.errors import BevhilError

    if argv is None and hasattr(signal, "SIGPIPE"):
        signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # `bevhil ... | head` ends quietly
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=log_level(args), format="%(levelname)s %(name)s: %(message)s")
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
