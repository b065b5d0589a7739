"""Help pages (issue 22, part 3): snapshots, no reStructuredText markup, every argument
described, the subcommands in order, --version, -v/-q after the subcommand.

The snapshots are ``tests/cli/help/<command>.txt`` at 100 columns. After changing a help
text on purpose, rewrite them with ``BEVHIL_UPDATE_HELP=1 pytest tests/cli/test_help.py``
and read the diff. Nested pages (``config list``, ``config show``) are snapshotted too.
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
SNAPSHOT = [*SUBCOMMANDS, "config list", "config show"]


def help_text(monkeypatch, *argv: str) -> str:
    monkeypatch.setenv("COLUMNS", "100")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), pytest.raises(SystemExit) as exc:
        main([*argv, "--help"])
    assert exc.value.code == 0
    return buf.getvalue()


@pytest.mark.parametrize("command", ["bevhil", *SNAPSHOT])
def test_help_snapshot(monkeypatch, command):
    text = help_text(monkeypatch, *([] if command == "bevhil" else command.split()))
    snap = HELP_DIR / f"{command.replace(' ', '-')}.txt"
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
    assert list(subparsers()) == ["demo", "simulate", "run", "ecu", "fault", "check-config", "config",
                                  "mapping", "report", "replay", "jitter", "sweep", "fmu",
                                  "install-systemd", "vcan-run", "completion"]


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


def test_help_of_bevhil_simulate_shows_its_real_signature_and_every_parameter():
    import inspect
    import pydoc

    import bevhil
    from bevhil.sim.offline import simulate as real

    sig = inspect.signature(bevhil.simulate)
    assert list(sig.parameters) == list(inspect.signature(real).parameters)
    assert sig.parameters["step_s"].kind is inspect.Parameter.KEYWORD_ONLY
    text = pydoc.render_doc(bevhil.simulate, renderer=pydoc.plaintext)
    assert "simulate(config: " in text and "*, step_s: float | None = None" in text
    assert "`" not in text and ":class:" not in text and ":func:" not in text
    for name in sig.parameters:  # each described, with its unit where it has one
        assert f"\n    {name}: " in text, name
    assert "step_s: RK4 step in s" in text
