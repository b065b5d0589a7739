"""Issue 22, part 3, second half: python-can's -i/-c/-b on every bus-facing command, one
--duration, --rate-hz that adapts only a loop.spin_s the user did not set, report --json,
mapping -o/--out, NO_COLOR, and shell completion. Real ``bevhil`` processes on python-can's
``virtual`` bus, a real pseudo-terminal, a real bash."""

from __future__ import annotations

import json
import os
import pty
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from bevhil.cli import build_parser, main

REPO = Path(__file__).resolve().parents[2]
BUS_COMMANDS = ("run", "ecu", "demo")


def cli(capsys, *argv):
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def one_line(capsys, *argv) -> str:
    rc, out, err = cli(capsys, *argv)
    assert rc == 2 and out == "" and err.count("\n") == 1 and "Traceback" not in err, (out, err)
    return err.rstrip("\n")


def bevhil(*args, env=None, **kw):
    return subprocess.run([sys.executable, "-m", "bevhil", *map(str, args)],
                          capture_output=True, text=True, timeout=180,
                          env={**os.environ, **(env or {})}, **kw)


# ------------------------------------------------------------------ bus flags, --duration

@pytest.mark.parametrize("command", BUS_COMMANDS)
def test_python_cans_short_bus_flags(command):
    args = build_parser().parse_args([command, "-i", "pcan", "-c", "PCAN_USBBUS1",
                                      "-b", "250000"])
    assert (args.interface, args.channel, args.bitrate) == ("pcan", "PCAN_USBBUS1", 250000)
    args = build_parser().parse_args([command, "--interface", "kvaser", "--channel", "0",
                                      "--bitrate", "125000"])
    assert (args.interface, args.channel, args.bitrate) == ("kvaser", "0", 125000)


@pytest.mark.parametrize("command", BUS_COMMANDS)
def test_unknown_interface_lists_python_cans(capsys, command):
    import can

    own = "pair or " if command == "demo" else ""  # demo's in-process pair (raw path)
    assert one_line(capsys, command, "-i", "nosuch", "-c", "x") == (
        f"error: --interface: expected {own}a python-can interface "
        f"({', '.join(sorted(can.VALID_INTERFACES))}), but got 'nosuch'")


def test_ecu_start_timeout_must_be_positive(capsys):
    assert one_line(capsys, "ecu", "-i", "virtual", "-c", "x", "--start-timeout", "0") == (
        "error: --start-timeout: expected a number > 0 (s), but got 0")


@pytest.mark.parametrize("command", BUS_COMMANDS)
def test_bitrate_must_be_positive(capsys, command):
    assert one_line(capsys, command, "-i", "virtual", "-c", "x", "-b", "0") == (
        "error: --bitrate: expected a bit rate > 0 in bit/s, but got 0")


@pytest.mark.parametrize("command", BUS_COMMANDS)
@pytest.mark.parametrize("value, line", [
    ("0", "error: --duration: expected a number > 0 (s), but got 0"),
    ("-1", "error: --duration: expected a number > 0 (s), but got -1"),
    ("nan", "error: --duration: expected a finite number > 0 (s), but got nan"),
])
def test_duration_means_one_thing(capsys, command, value, line):
    assert one_line(capsys, command, "-i", "virtual", "-c", "x", "--duration", value) == line


def test_duration_help_is_the_same_everywhere():
    parser = build_parser()
    (sub,) = [a for a in parser._actions if a.dest == "command"]
    helps = {c: next(a.help for a in sub.choices[c]._actions if "--duration" in a.option_strings)
             for c in BUS_COMMANDS}
    assert all(h.startswith("seconds to run, > 0 (default: ") for h in helps.values()), helps


# ------------------------------------------------------------------ --rate-hz and spin_s

def _run(tmp_path, *extra, env=None):
    return bevhil("run", "-i", "virtual", "-c", uuid.uuid4().hex, "-b", "250000",
                  "--duration", "0.3", *extra, env=env, cwd=tmp_path)


def test_rate_hz_keeps_a_spin_the_user_set_and_says_when_it_cannot(capsys, tmp_path,
                                                                     monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "spin.toml").write_text("[loop]\nspin_s = 0.0003\n")
    assert one_line(capsys, "run", "-i", "virtual", "-c", uuid.uuid4().hex, "--no-record",
                    "--rate-hz", "5000", "--config", "spin.toml") == (
        "error: --rate-hz: expected a loop period (1/5000 Hz = 200 us) longer than "
        "loop.spin_s (300 us, set in spin.toml), but got 5000 Hz; lower loop.spin_s or the "
        "rate")


def test_rate_hz_adapts_only_the_default_spin():
    from bevhil.cli.run import _fit_spin_to_rate
    from bevhil.config import Config, load_config

    cfg = _fit_spin_to_rate(Config(), 5000.0)  # nobody set spin_s: half the 200 us period
    assert cfg.loop.spin_s == pytest.approx(100e-6)
    assert _fit_spin_to_rate(Config(), 1000.0).loop.spin_s == Config().loop.spin_s
    tmp = Path(os.environ.get("TMPDIR", "/tmp")) / f"spin-{uuid.uuid4().hex}.toml"
    tmp.write_text("[loop]\nspin_s = 0.00015\n")
    try:  # set by the user, and it fits the 200 us period: kept as it is
        assert _fit_spin_to_rate(load_config(tmp), 5000.0).loop.spin_s == 0.00015
    finally:
        tmp.unlink()


# ------------------------------------------------------------------ report --json, -b in meta

def test_run_records_the_bitrate_and_report_json(tmp_path, capsys):
    r = _run(tmp_path, "--record", "rec", "--rate-hz", "5000", "-v")
    assert r.returncode == 0, r.stderr
    assert "loop.spin_s (not set, default 200 us) becomes 100 us" in r.stderr
    meta = json.loads((tmp_path / "rec" / "meta.json").read_text())
    assert meta["bus_settings"]["bitrate"] == 250000
    out = tmp_path / "out" / "r.json"  # (--json -: tests/reports/test_report_losses.py)
    assert main(["report", str(tmp_path / "rec"), "--json", str(out)]) == 0
    assert "cycles; lateness p50" in capsys.readouterr().out  # and the summary as before
    doc = json.loads(out.read_text())
    assert doc["schema"] == "bevhil.report/2"
    assert doc == json.loads((tmp_path / "rec" / "report.json").read_text())


def test_report_json_path_checked_before_the_report(capsys, tmp_path):
    (tmp_path / "d").mkdir()
    assert one_line(capsys, "report", tmp_path / "nothere", "--json", tmp_path / "d") == (
        f"error: --json {tmp_path / 'd'}: expected a writable file path, but got a directory")


def test_mapping_out(capsys, tmp_path):
    out = tmp_path / "m.toml"
    rc, stdout, err = cli(capsys, "mapping", REPO / "dbc" / "bevhil.dbc", "--out", out)
    assert rc == 0 and stdout == "" and err == f"wrote {out}\n"
    assert "[command]" in out.read_text() or "command" in out.read_text()


# ------------------------------------------------------------------ NO_COLOR

def _status_bytes(tmp_path, env) -> bytes:
    """``bevhil run`` on a pseudo-terminal for 1 s: what it wrote there."""
    master, slave = pty.openpty()
    try:
        p = subprocess.Popen([sys.executable, "-m", "bevhil", "run", "-i", "virtual", "-c",
                              uuid.uuid4().hex, "--no-record", "--duration", "1"],
                             stdout=slave, stderr=subprocess.PIPE, cwd=tmp_path,
                             env={**os.environ, "TERM": "xterm", **env})
        os.close(slave)
        chunks = []
        while True:
            try:
                b = os.read(master, 4096)
            except OSError:  # EIO: the child closed its side
                break
            if not b:
                break
            chunks.append(b)
        assert p.wait(timeout=120) == 0, p.stderr.read()
        p.stderr.close()
    finally:
        os.close(master)
    return b"".join(chunks)


def test_status_line_without_escapes_under_no_color(tmp_path):
    """A real terminal (a pty) with NO_COLOR: the status line, and not one escape byte.
    Without NO_COLOR the line ends in ESC [ K (the unit test below)."""
    out = _status_bytes(tmp_path, {"NO_COLOR": "1"})
    assert b"\rSafeState " in out  # the live status line, the DBC's state spelling
    assert b"\x1b" not in out, out[:300]


def test_status_line_pads_instead_of_erasing_on_a_dumb_terminal():
    import io

    from bevhil.cli.term import StatusLine, plain_terminal

    assert plain_terminal({"TERM": "dumb"}) and plain_terminal({"NO_COLOR": "1"})
    assert not plain_terminal({"TERM": "xterm", "NO_COLOR": ""})
    buf = io.StringIO()
    line = StatusLine(buf, plain=True)
    line.show("Running  SOC 80.00 %")
    line.show("Running  SOC 9 %")
    line.end()
    assert buf.getvalue() == "\rRunning  SOC 80.00 %\rRunning  SOC 9 %    \n"
    buf = io.StringIO()
    StatusLine(buf, plain=False).show("Running")
    assert buf.getvalue() == "\rRunning\x1b[K"


# ------------------------------------------------------------------ completion

def _complete(script: str, *words: str) -> list[str]:
    drive = (f"source {script}\n"
             'COMP_WORDS=("$@"); COMP_CWORD=$((${#COMP_WORDS[@]}-1)); COMP_LINE="$*"; '
             'COMP_POINT=${#COMP_LINE}; COMPREPLY=(); _shtab_bevhil; '
             "printf '%s\\n' \"${COMPREPLY[@]}\"\n")
    r = subprocess.run(["bash", "-c", drive, "bash", *words], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    return r.stdout.split()


@pytest.mark.skipif(shutil.which("bash") is None, reason="no bash")
def test_bash_completion(tmp_path, capsys):
    assert main(["completion", "bash"]) == 0
    script = tmp_path / "bevhil.bash"
    script.write_text(capsys.readouterr().out)
    from bevhil.cli import SUBCOMMANDS

    assert _complete(script, "bevhil", "") == list(SUBCOMMANDS)
    assert {"-i", "-c", "-b", "--rate-hz", "--config"} <= set(_complete(script, "bevhil", "run",
                                                                        "-"))
    assert _complete(script, "bevhil", "simulate", "--scenario", "hill-") == ["hill-up",
                                                                             "hill-down"]
    assert _complete(script, "bevhil", "run", "--config", "bev") == ["bev-realistic"]
    assert _complete(script, "bevhil", "config", "show", "") == ["paper-2010",
                                                                 "bev-realistic",
                                                                 "sweep-example"]


@pytest.mark.parametrize("shell", ["zsh", "tcsh"])
def test_other_shells_get_a_script(capsys, shell):
    assert main(["completion", shell]) == 0
    text = capsys.readouterr().out
    assert "bevhil" in text and "check-config" in text and "hill-up" in text
