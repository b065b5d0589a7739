"""Help pages (issue 22, part 3): snapshots, no reStructuredText markup, every argument
described, the subcommands in order, --version, -v/-q after the subcommand.

The snapshots are ``tests/cli/help/<command>.txt`` at 100 columns. After changing a help
text on purpose, rewrite them with ``BEVHIL_UPDATE_HELP=1 pytest tests/cli/test_help.py``
and read the diff. ``bevhil run`` and ``bevhil report`` are not snapshotted yet (both are
being changed as this is written).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import logging
import os
from pathlib import Path

import pytest

from bevhil import __version__
from bevhil.cli import SUBCOMMANDS, build_parser, log_level, main

HELP_DIR = Path(__file__).with_name("help")
SNAPSHOT = [c for c in SUBCOMMANDS if c not in ("run", "report")]


def help_text(monkeypatch, *argv: str) -> str:
    monkeypatch.setenv("COLUMNS", "100")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), pytest.raises(SystemExit) as exc:
        main([*argv, "--help"])
    assert exc.value.code == 0
    return buf.getvalue()


@pytest.mark.parametrize("command", ["bevhil", *SNAPSHOT])
def test_help_snapshot(monkeypatch, command):
    text = help_text(monkeypatch, *([] if command == "bevhil" else [command]))
    snap = HELP_DIR / f"{command}.txt"
    if os.environ.get("BEVHIL_UPDATE_HELP") == "1":
        HELP_DIR.mkdir(exist_ok=True)
        snap.write_text(text)
    assert snap.exists(), f"no snapshot {snap}: run with BEVHIL_UPDATE_HELP=1"
    assert text == snap.read_text(), (
        f"`bevhil {command} --help` changed; if on purpose: BEVHIL_UPDATE_HELP=1 pytest {__file__}")


def subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


def test_subcommands_in_a_sensible_order():
    assert list(subparsers()) == ["demo", "simulate", "run", "ecu", "check-config", "mapping",
                                  "report", "jitter", "sweep", "fmu", "install-systemd", "vcan-run"]


@pytest.mark.parametrize("command", list(SUBCOMMANDS))
def test_no_markup_and_every_argument_described(monkeypatch, command):
    text = help_text(monkeypatch, command)
    assert "``" not in text and "`" not in text and ":mod:" not in text and ":func:" not in text
    p = subparsers()[command]
    for action in p._actions:
        assert action.help and action.help != argparse.SUPPRESS, (command, action.dest)


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out == f"bevhil {__version__}\n"


@pytest.mark.parametrize("argv, level", [
    (["report", "x"], logging.WARNING),
    (["-v", "report", "x"], logging.INFO),
    (["-v", "-v", "report", "x"], logging.DEBUG),
    (["-q", "report", "x"], logging.ERROR),
    (["report", "-v", "x"], logging.INFO),        # after the subcommand
    (["-v", "report", "-v", "x"], logging.DEBUG),  # before and after add up
    (["report", "-q", "-q", "x"], logging.CRITICAL),
])
def test_verbose_and_quiet_before_or_after_the_subcommand(argv, level):
    assert log_level(build_parser().parse_args(argv)) == level
