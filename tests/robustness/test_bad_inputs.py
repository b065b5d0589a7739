"""Bad configs and DBC files (issue 7 §6): one clear line naming the file and the thing,
exit status 2, no traceback, through the real CLI.

The bad values are generated from the schema (``bevhil.config.schema.SECTIONS``): for
every field of every section a value of the wrong type, and each bound crossed (just
outside, NaN and infinity for numbers); plus an unknown key in every section and an
unknown section. All of them go through ``bevhil.cli.main`` in-process (``check-config``
and ``run``, the same code as the console script; fast), and one per section and kind
through a real ``python -m bevhil`` subprocess. The corrupted DBC files (missing message,
overlapping signals, signals that do not fit the DLC, a signal wider than the frame,
unparseable and truncated text, binary garbage, an empty file, a missing file) go through
real subprocesses of both commands.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from bevhil.cli import main
from bevhil.config.schema import SECTIONS

REPO = Path(__file__).resolve().parents[2]
DBC = REPO / "dbc" / "bevhil.dbc"
BEVHIL = [sys.executable, "-m", "bevhil"]


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return str(v)


def bad_values(check) -> list[tuple[str, object]]:
    """(what, value) pairs that ``check`` must reject."""
    k = check.kind
    if k == "bool":
        return [("wrong type", 1), ("wrong type", "true")]
    if k == "string":
        return [("wrong type", 5), ("wrong type", [1])]
    if k == "choice":
        return [("not a choice", "no-such-choice"), ("wrong type", 1)]
    if k == "int_list":
        return [("wrong type", "0"), ("negative item", [-1]), ("float item", [1.5]),
                ("bool item", [True])]
    out = [("wrong type", "1"), ("wrong type", True)]
    if k == "integer":
        out.append(("float for an integer", 1.5))
    else:
        out.append(("nan", math.nan))
        if not check.allow_inf:
            out.append(("inf", math.inf))
    step = 1 if k == "integer" else max(abs(check.lo or 0.0), abs(check.hi or 0.0), 1.0) * 1e-3
    if check.lo is not None:
        v = check.lo if check.lo_open else check.lo - step
        out.append(("below range", int(v) if k == "integer" else float(v)))
    if check.hi is not None:
        v = check.hi if check.hi_open else check.hi + step
        out.append(("above range", int(v) if k == "integer" else float(v)))
    return out


CASES = [(sec, f.name, what, v)
         for sec, cls in SECTIONS.items() for f in dataclasses.fields(cls)
         for what, v in bad_values(f.metadata["check"])]
IDS = [f"{s}.{n}-{w.replace(' ', '_')}-{i}" for i, (s, n, w, v) in enumerate(CASES)]


def write_cfg(tmp_path: Path, text: str) -> Path:
    p = tmp_path / f"bad-{uuid.uuid4().hex[:8]}.toml"
    p.write_text(text)
    return p


def assert_one_line(err: str, out: str, prefix: str):
    assert err.count("\n") == 1 and err.endswith("\n"), repr(err)
    assert err.startswith(prefix), f"{err!r} does not start with {prefix!r}"
    assert "Traceback" not in err and ", but " in err
    assert out == ""


def cli(capsys, *argv) -> tuple[int, str, str]:
    rc = main(list(argv))
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


@pytest.mark.parametrize("sec, name, what, value", CASES, ids=IDS)
def test_every_bad_field_is_one_line_exit_2(tmp_path, capsys, sec, name, what, value):
    p = write_cfg(tmp_path, f"[{sec}]\n{name} = {toml_value(value)}\n")
    prefix = f"error: {p}: {sec}.{name}: expected "
    rc, out, err = cli(capsys, "check-config", str(p))
    assert rc == 2
    assert_one_line(err, out, prefix)
    rc, out, err = cli(capsys, "run", "--config", str(p), "--interface", "virtual",
                       "--channel", uuid.uuid4().hex, "--duration", "0.05", "--no-record")
    assert rc == 2
    assert_one_line(err, out, prefix)


def test_the_generated_cases_cover_every_field():
    fields = {(s, f.name) for s, c in SECTIONS.items() for f in dataclasses.fields(c)}
    assert {(s, n) for s, n, _, _ in CASES} == fields
    assert len(CASES) >= 2 * len(fields)


@pytest.mark.parametrize("sec", list(SECTIONS))
def test_unknown_key_in_every_section(tmp_path, capsys, sec):
    p = write_cfg(tmp_path, f"[{sec}]\nno_such_key_xyz = 1\n")
    rc, out, err = cli(capsys, "check-config", str(p))
    assert rc == 2
    assert_one_line(err, out, f"error: {p}: {sec}.no_such_key_xyz: expected one of the "
                              f"known keys (")
    assert err.rstrip().endswith("but got an unknown key")


@pytest.mark.parametrize("text, thing", [
    ("[nosuchsection]\nx = 1\n", "nosuchsection: expected one of the known sections"),
    ("[loop\nrate_hz = 1000\n", "expected valid TOML, but got: "),
    ("loop = 3\n", "loop: expected a table, but got 3"),
    ("[battery]\nsoc_min = 0.9\nsoc_max = 0.5\n", "battery.soc_max: expected a number > "),
    # rate_hz alone is in range, but the default spin_s is then not below the period
    ("[loop]\nrate_hz = 5000\n", "loop.spin_s: expected a number < the loop period"),
    ("[loop]\nrate_hz = 333\n", "loop.rate_hz: expected a rate at which every DBC cycle"),
])
def test_file_level_and_cross_field_errors(tmp_path, capsys, text, thing):
    p = write_cfg(tmp_path, text)
    for argv in (("check-config", str(p)),
                 ("run", "--config", str(p), "--interface", "virtual", "--channel",
                  uuid.uuid4().hex, "--duration", "0.05", "--no-record")):
        rc, out, err = cli(capsys, *argv)
        assert rc == 2, (argv, err)
        assert_one_line(err, out, "error: ")
        assert thing in err, err
        if "spin_s" in thing or "TOML" in thing or "section" in thing:
            assert str(p) in err


def test_missing_and_unreadable_config(tmp_path, capsys):
    p = tmp_path / "nope.toml"
    rc, out, err = cli(capsys, "check-config", str(p))
    assert rc == 2
    assert_one_line(err, out, f"error: {p}: expected a readable TOML file")
    q = tmp_path / "latin1.toml"
    q.write_bytes(b"[bus]\ndbc = \"\xff\"\n")
    rc, out, err = cli(capsys, "check-config", str(q))
    assert rc == 2
    assert_one_line(err, out, f"error: {q}: expected a readable UTF-8 TOML file")


# ---- real subprocesses ------------------------------------------------------------------

def _one_per_section_and_kind():
    seen, out = set(), []
    for sec, name, what, value in CASES:
        kind = dataclasses.fields(SECTIONS[sec])[[f.name for f in dataclasses.fields(
            SECTIONS[sec])].index(name)].metadata["check"].kind
        for key in (("sec", sec), ("kind", kind, what)):
            if key not in seen:
                seen.add(key)
                out.append((sec, name, what, value))
                break
    return out


SUBPROCESS_CASES = _one_per_section_and_kind()


@pytest.mark.slow
@pytest.mark.parametrize("sec, name, what, value", SUBPROCESS_CASES,
                         ids=[f"{s}.{n}-{w.replace(' ', '_')}" for s, n, w, _ in
                              SUBPROCESS_CASES])
def test_bad_field_through_a_real_process(tmp_path, sec, name, what, value):
    p = write_cfg(tmp_path, f"[{sec}]\n{name} = {toml_value(value)}\n")
    prefix = f"error: {p}: {sec}.{name}: expected "
    for argv in (("check-config", str(p)),
                 ("run", "--config", str(p), "--interface", "virtual", "--channel",
                  uuid.uuid4().hex, "--duration", "0.05", "--no-record")):
        r = subprocess.run([*BEVHIL, *argv], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2, r.stderr
        assert_one_line(r.stderr, r.stdout, prefix)


def _dbc_cases() -> dict[str, tuple[str, str]]:
    """name -> (DBC text, what the one line must name)."""
    src = DBC.read_text()
    out, skip = [], False
    for line in src.splitlines(True):  # drop PlantStatus: its BO_ block and every reference
        if line.startswith("BO_ 784 "):
            skip = True
            continue
        if skip:
            skip = bool(line.strip())
            continue
        if re.search(r"\b784\b", line):
            continue
        out.append(line)
    cases = {
        "missing_message": ("".join(out), 'message "PlantStatus", but it is missing'),
        "overlapping_signals": (src.replace("SG_ Enable : 36|1@1+", "SG_ Enable : 35|1@1+"),
                                "Enable and ControlMode are overlapping"),
        "dlc_too_short": (src.replace("BO_ 512 MotorStatus: 8", "BO_ 512 MotorStatus: 4"),
                          "does not fit in message MotorStatus"),
        "signal_wider_than_frame": (src.replace("SG_ SOC : 32|16@1+", "SG_ SOC : 32|40@1+"),
                                    "SOC does not fit in message BatteryStatus"),
        "signal_too_narrow": (src.replace("SG_ AliveCounter : 48|4@1+",
                                          "SG_ AliveCounter : 48|3@1+"),
                              'signal "AliveCounter" in message "MotorCommand": expected 4 '
                              "bits, but got 3"),
        "unparseable": (src.replace("BO_ 256 MotorCommand: 8 ECU", "BO_ 256 MotorCommand 8 ECU"),
                        "Invalid syntax at line "),
        "truncated": (src[:len(src) // 3], "expected "),
        "binary_garbage": ("\x00\x01\xfe\xff garbage {{{ \n\x07\n", "Invalid syntax"),
        "empty": ("", "Invalid syntax"),
    }
    return cases


DBC_CASES = _dbc_cases()


@pytest.mark.slow
@pytest.mark.parametrize("name", list(DBC_CASES))
def test_corrupted_dbc_is_one_line_exit_2(tmp_path, name):
    text, thing = DBC_CASES[name]
    dbc = tmp_path / f"{name}.dbc"
    dbc.write_bytes(text.encode("latin-1"))
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[bus]\ndbc = "{dbc.name}"\n')
    for argv in (("check-config", str(cfg)),
                 ("run", "--config", str(cfg), "--interface", "virtual", "--channel",
                  uuid.uuid4().hex, "--duration", "0.05", "--no-record")):
        r = subprocess.run([*BEVHIL, *argv], capture_output=True, text=True, timeout=120,
                           errors="replace")
        assert r.returncode == 2, (argv, r.stderr)
        assert_one_line(r.stderr, r.stdout, f"error: {dbc}: ")
        assert thing in r.stderr, r.stderr
        line = r.stderr
        assert all(ch.isprintable() for ch in line.rstrip("\n")), repr(line)


@pytest.mark.slow
@pytest.mark.parametrize("dbc", ["/nonexistent/dir/x.dbc", "missing.dbc"])
def test_missing_dbc_file(tmp_path, dbc):
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[bus]\ndbc = "{dbc}"\n')
    for argv in (("check-config", str(cfg)),
                 ("run", "--config", str(cfg), "--interface", "virtual", "--channel",
                  uuid.uuid4().hex, "--duration", "0.05", "--no-record")):
        r = subprocess.run([*BEVHIL, *argv], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2, r.stderr
        assert_one_line(r.stderr, r.stdout, "error: bus.dbc: expected an existing DBC file")
        assert dbc in r.stderr
