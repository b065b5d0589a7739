"""analyze_capture, format_table and ``bevhil jitter`` on captures written by python-can."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import can
import jsonschema
import pytest

from bevhil.cli import jitter as jitter_cli
from bevhil.errors import ConfigError, DbcError
from bevhil.reports.capture import RESULT_SCHEMA, SCHEMA_ID, CaptureError, analyze_capture

T0 = 1_700_000_000.0
DBC_TEXT = """VERSION ""

NS_ :

BS_:

BU_: ECU

BO_ 291 MotorStatus: 8 ECU
 SG_ Speed : 0|16@1+ (1,0) [0|65535] "rpm" Vector__XXX

BO_ 2566848513 BmsStatus: 8 ECU
 SG_ Soc : 0|8@1+ (1,0) [0|255] "%" Vector__XXX

BO_ 1024 EventMsg: 1 ECU
 SG_ Flag : 0|1@1+ (1,0) [0|1] "" Vector__XXX

BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;
BA_DEF_DEF_ "GenMsgCycleTime" 0;
BA_ "GenMsgCycleTime" BO_ 291 10;
BA_ "GenMsgCycleTime" BO_ 2566848513 100;
"""


@pytest.fixture
def dbc(tmp_path) -> Path:
    p = tmp_path / "tiny.dbc"
    p.write_text(DBC_TEXT)
    return p


def frames():
    """0x123 every 10 ms with deterministic jitter and a gap; BmsStatus (extended)
    every 100 ms; 0x555 (not in the DBC) every 20 ms; 0x7E0 once."""
    msgs = []
    for k in range(400):
        if k in (200, 201, 202):
            continue  # gap of 4 periods
        off = (k % 10) * 9e-6 + (1200e-6 if k == 77 else 0.0)
        msgs.append(can.Message(timestamp=T0 + k * 0.010 + off, arbitration_id=0x123,
                                is_extended_id=False, data=bytes(8), channel=0))  # fmt: skip
    for k in range(40):
        msgs.append(can.Message(timestamp=T0 + k * 0.100 + 0.0003, arbitration_id=0x18FF0001,
                                is_extended_id=True, data=bytes(8), channel=0))  # fmt: skip
    for k in range(200):
        msgs.append(can.Message(timestamp=T0 + k * 0.020 + 0.0005, arbitration_id=0x555,
                                is_extended_id=False, data=bytes(2), channel=0))  # fmt: skip
    msgs.append(can.Message(timestamp=T0 + 1.0001, arbitration_id=0x7E0, is_extended_id=False,
                            data=bytes(1), channel=0))  # fmt: skip
    msgs.sort(key=lambda m: m.timestamp)
    return msgs


def write(path: Path, msgs) -> Path:
    with can.Logger(str(path)) as w:
        for m in msgs:
            w.on_message_received(m)
    return path


def by_hex(result):
    return {(m["id_hex"], m["direction"]): m for m in result["messages"]}


# --------------------------------------------------------------------------- schema


def check(obj, schema):
    """JSON Schema validation by ``jsonschema`` (an independent checker of the schema the
    code publishes); non-finite numbers are not JSON either."""
    jsonschema.validate(obj, schema, cls=jsonschema.Draft202012Validator)
    json.dumps(obj, allow_nan=False)


def test_result_follows_schema_and_is_json(tmp_path, dbc):
    r = analyze_capture(write(tmp_path / "c.log", frames()), dbc_path=dbc)
    check(r, RESULT_SCHEMA)
    assert r["schema"] == SCHEMA_ID
    assert json.loads(json.dumps(r, allow_nan=False)) == r
    assert [m["id_hex"] for m in r["messages"]] == ["0x123", "0x555", "0x7E0", "0x18FF0001"]


# --------------------------------------------------------------------------- statistics


def test_statistics_with_dbc(tmp_path, dbc):
    r = analyze_capture(write(tmp_path / "c.log", frames()), dbc_path=dbc)
    assert r["frames"] == 397 + 40 + 200 + 1
    assert r["duration_s"] == pytest.approx(3.99 + 81e-6, abs=1e-9)
    assert r["capture"]["start_timestamp"] == pytest.approx(T0, abs=1e-6)
    assert r["capture"]["reader"] == "bevhil-candump"
    m = by_hex(r)
    motor = m[("0x123", "rx")]
    assert (motor["name"], motor["count"]) == ("MotorStatus", 397)
    assert (motor["nominal_period_s"], motor["nominal_source"]) == (0.010, "dbc")
    assert motor["gaps"]["count"] == 1
    assert motor["gaps"]["max_s"] == pytest.approx(0.040 + 9e-6 * (3 - 9), abs=1e-9)
    assert motor["gaps"]["at_s"] == pytest.approx(1.99 + 81e-6, abs=1e-9)
    # outside 10 %: into and out of frame 77 (+/-1.2 ms), and the gap.
    assert motor["outside_10pct"] == 3
    lat = motor["lateness_us"]
    assert lat["max"] == pytest.approx(1200 + 63, abs=1e-3)
    # Against each frame's own slot: the sender's offsets (k % 10) * 9 us, exactly; the
    # frames after the gap are not re-anchored on (lateness is not shifted by frame 203's).
    assert (lat["p50"], lat["p90"], lat["p99"]) == (45.0, 81.0, 81.0)
    assert lat["count"] == 396
    assert sum(lat["histogram"]["count"]) == 396
    assert lat["histogram"]["us"] == [0, 9, 18, 27, 36, 45, 54, 63, 72, 81, 1262]
    missed = motor["missed"]
    assert (missed["count"], missed["run_count"], missed["longest_run"]) == (3, 1, 3)
    assert missed["runs"] == [{"at_s": pytest.approx(2.0, abs=1e-9), "slots": 3}]
    assert missed["fraction"] == pytest.approx(3 / 400)
    assert by_hex(r)[("0x18FF0001", "rx")]["missed"]["count"] == 0
    bms = m[("0x18FF0001", "rx")]
    assert (bms["name"], bms["extended"], bms["nominal_period_s"]) == ("BmsStatus", True, 0.1)
    assert bms["period"]["std_s"] < 1e-9 and bms["outside_10pct"] == 0
    other = m[("0x555", "rx")]
    assert (other["name"], other["nominal_source"]) == (None, "estimated")
    assert other["nominal_period_s"] == pytest.approx(0.020, abs=1e-9)
    assert other["lateness_us"]["max"] < 1e-3
    once = m[("0x7E0", "rx")]
    assert once["count"] == 1 and once["period"] is None and once["lateness_us"] is None


def test_without_dbc_everything_is_estimated(tmp_path):
    r = analyze_capture(write(tmp_path / "c.log", frames()))
    assert r["capture"]["dbc"] is None
    assert all(m["name"] is None for m in r["messages"])
    assert {m["nominal_source"] for m in r["messages"]} == {"estimated", None}
    motor = by_hex(r)[("0x123", "rx")]
    # Median of the first 100 periods: 9 of 10 are T + 9 us.
    assert motor["nominal_period_s"] == pytest.approx(0.010009, abs=1e-9)


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".csv"])
def test_formats_agree_with_candump(tmp_path, dbc, suffix):
    msgs = frames()
    ref = analyze_capture(write(tmp_path / "c.log", msgs), dbc_path=dbc)
    other = analyze_capture(write(tmp_path / f"c{suffix}", msgs), dbc_path=dbc)
    assert other["capture"]["reader"] == "python-can"
    assert other["frames"] == ref["frames"]
    assert other["duration_s"] == pytest.approx(ref["duration_s"], abs=1e-6)
    assert len(other["messages"]) == len(ref["messages"])
    for a, b in zip(ref["messages"], other["messages"], strict=True):
        assert_same(a, b)


def test_python_can_reader_agrees_with_fast_path(tmp_path, dbc):
    path = write(tmp_path / "c.log", frames())
    fast = analyze_capture(path, dbc_path=dbc)
    slow = analyze_capture(path, dbc_path=dbc, reader="python-can")
    for a, b in zip(fast["messages"], slow["messages"], strict=True):
        assert_same(a, b)


def assert_same(a, b):
    """Equal within the formats' 1 us timestamp resolution (floats near 1.7e9 s
    carry 0.24 us steps; lateness bins are 1 us)."""
    for k in ("id", "id_hex", "extended", "name", "direction", "count", "nominal_source",
              "outside_10pct", "out_of_order"):  # fmt: skip
        assert a[k] == b[k], (a["id_hex"], k)
    for k in ("first_s", "last_s", "nominal_period_s"):
        assert a[k] == pytest.approx(b[k], abs=1e-6), (a["id_hex"], k)
    if a["period"] is not None:
        for k, v in a["period"].items():
            assert v == pytest.approx(b["period"][k], abs=1e-6), (a["id_hex"], k)
    if a["gaps"] is not None:
        assert a["gaps"]["count"] == b["gaps"]["count"]
    if a["missed"] is not None:
        for k in ("count", "run_count", "longest_run", "resyncs"):
            assert a["missed"][k] == b["missed"][k], (a["id_hex"], k)
        for x, y in zip(a["missed"]["runs"], b["missed"]["runs"], strict=True):
            assert x["slots"] == y["slots"] and x["at_s"] == pytest.approx(y["at_s"], abs=1e-6)
    if a["lateness_us"] is not None:
        for k, v in a["lateness_us"].items():
            if k == "histogram":  # 1 us bins: a value may fall into the next one
                assert sum(v["count"]) == sum(b["lateness_us"][k]["count"]), a["id_hex"]
                continue
            assert v == pytest.approx(b["lateness_us"][k], abs=1.0), (a["id_hex"], k)


def test_direction_kept_where_the_format_has_it(tmp_path):
    msgs = [can.Message(timestamp=T0 + k * 0.01, arbitration_id=0x321, is_extended_id=False,
                        is_rx=(k % 2 == 0), data=b"\x00", channel=0) for k in range(20)]  # fmt: skip
    for suffix in (".log", ".asc", ".blf"):
        r = analyze_capture(write(tmp_path / f"d{suffix}", msgs))
        assert [(m["direction"], m["count"]) for m in r["messages"]] == [("rx", 10), ("tx", 10)]
        assert r["messages"][1]["period"]["mean_s"] == pytest.approx(0.02, abs=1e-6)
    r = analyze_capture(write(tmp_path / "d.csv", msgs))  # csv has no direction column
    assert [(m["direction"], m["count"]) for m in r["messages"]] == [("rx", 20)]


def test_candump_without_direction_error_and_remote_frames(tmp_path):
    p = tmp_path / "raw.log"
    p.write_text(
        "(1700000000.000000) can0 123#11\n"
        "\n"
        "(1700000000.010000) can0 123#22   \r\n"
        "(1700000000.015000) can0 20000080#0000000000000000\n"
        "(1700000000.016000) can0 456#R\n"
        "(1700000000.018000) can0 18DAF110##1AABB\n"
        "(1700000000.020000) vcan1 123#33"  # no trailing newline
    )
    r = analyze_capture(p)
    assert r["frames"] == 6
    assert (r["capture"]["error_frames"], r["capture"]["remote_frames"]) == (1, 1)
    m = by_hex(r)
    assert m[("0x123", "rx")]["count"] == 3
    assert m[("0x123", "rx")]["period"]["mean_s"] == pytest.approx(0.01, abs=1e-12)
    assert m[("0x18DAF110", "rx")]["extended"] is True
    slow = analyze_capture(p, reader="python-can")
    assert slow["capture"]["error_frames"] == 1 and slow["capture"]["remote_frames"] == 1
    assert [x["id_hex"] for x in slow["messages"]] == [x["id_hex"] for x in r["messages"]]


def test_large_chunking_gives_same_result(tmp_path, dbc):
    path = write(tmp_path / "c.log", frames())
    assert analyze_capture(path, dbc, chunk_frames=7) == analyze_capture(path, dbc)
    blf = write(tmp_path / "c.blf", frames())
    assert analyze_capture(blf, dbc, chunk_frames=5) == analyze_capture(blf, dbc)


# --------------------------------------------------------------------------- --id


def test_id_filter_by_name_hex_and_decimal(tmp_path, dbc):
    path = write(tmp_path / "c.log", frames())
    r = analyze_capture(path, dbc_path=dbc, ids=["BmsStatus", "0x555", "291"])
    assert [m["id_hex"] for m in r["messages"]] == ["0x123", "0x555", "0x18FF0001"]
    assert r["not_seen"] == []
    r = analyze_capture(path, dbc_path=dbc, ids=["EventMsg", "0x124"])
    assert r["messages"] == [] and r["not_seen"] == ["EventMsg", "0x124"]
    assert r["frames"] == 638  # frames counts the whole capture


def test_unknown_id_name_messages(tmp_path, dbc):
    path = write(tmp_path / "c.log", frames())
    with pytest.raises(ConfigError) as exc:
        analyze_capture(path, dbc_path=dbc, ids=["Nope"])
    assert str(exc.value) == (
        f"--id 'Nope': expected a message name in {dbc} or a number such as 0x123 or 291, "
        "but got 'Nope'"
    )
    with pytest.raises(ConfigError) as exc:
        analyze_capture(path, ids=["MotorStatus"])
    assert str(exc.value) == (
        "--id 'MotorStatus': expected a message name (no DBC given) or a number such as "
        "0x123 or 291, but got 'MotorStatus'"
    )
    with pytest.raises(ConfigError) as exc:
        analyze_capture(path, ids=["0x20000000"])
    assert str(exc.value) == (
        "--id '0x20000000': expected a CAN id from 0 to 0x1FFFFFFF, but got '0x20000000'"
    )


# --------------------------------------------------------------------------- errors


def test_file_errors(tmp_path):
    with pytest.raises(CaptureError) as exc:
        analyze_capture(tmp_path / "missing.log")
    assert str(exc.value) == (
        f"{tmp_path / 'missing.log'}: expected an existing CAN log file, but got no such file"
    )
    txt = tmp_path / "c.txt"
    txt.write_text("x")
    with pytest.raises(CaptureError) as exc:
        analyze_capture(txt)
    assert str(exc.value) == (
        f"{txt}: expected a CAN log ending in .asc, .blf, .csv, .db, .log, .mf4, .trc "
        "(or those + .gz), but got '.txt'"
    )
    d = tmp_path / "dir.log"
    d.mkdir()
    with pytest.raises(CaptureError) as exc:
        analyze_capture(d)
    assert str(exc.value) == f"{d}: expected a CAN log file, but got a directory"


def test_malformed_candump_line_names_file_and_line(tmp_path):
    p = tmp_path / "bad.log"
    p.write_text("(1.000000) can0 123#00\n(1.010000) can0 123#00\nhello world\n")
    with pytest.raises(CaptureError) as exc:
        analyze_capture(p)
    assert str(exc.value) == (
        f"{p}:3: expected a candump -L line such as '(1700000000.000000) can0 123#0102', "
        "but got 'hello world'"
    )


def test_corrupt_blf(tmp_path):
    p = tmp_path / "bad.blf"
    p.write_bytes(b"LOGG" + bytes(20))
    with pytest.raises(CaptureError) as exc:
        analyze_capture(p)
    assert str(exc.value).startswith(f"{p}: expected a valid .blf CAN log, but got ")


def test_dbc_errors(tmp_path):
    path = write(tmp_path / "c.log", frames()[:5])
    with pytest.raises(DbcError) as exc:
        analyze_capture(path, dbc_path=tmp_path / "none.dbc")
    assert str(exc.value) == (
        f"{tmp_path / 'none.dbc'}: expected an existing DBC file, but got no such file"
    )
    bad = tmp_path / "bad.dbc"
    bad.write_text("BO_ what is this\n")
    with pytest.raises(DbcError) as exc:
        analyze_capture(path, dbc_path=bad)
    assert str(exc.value).startswith(f"{bad}: expected a valid DBC file, but got ")


# --------------------------------------------------------------------------- CLI


def parse(argv):
    parser = argparse.ArgumentParser(prog="bevhil")
    sub = parser.add_subparsers(dest="command")
    p = jitter_cli.add_parser(sub)
    assert isinstance(p, argparse.ArgumentParser)
    return parser.parse_args(argv)


def test_cli_table_and_json(tmp_path, dbc, capsys):
    path = write(tmp_path / "c.log", frames())
    out = tmp_path / "out.json"
    args = parse(["jitter", str(path), "--dbc", str(dbc), "--id", "MotorStatus",
                  "--id", "0x555", "--json", str(out)])  # fmt: skip
    assert jitter_cli.run(args) == 0
    text = capsys.readouterr().out
    lines = text.splitlines()
    assert lines[0] == f"{path}: 638 frames in 3.990 s (.log, 0 error, 0 remote)"
    assert lines[2].split()[:5] == ["id", "name", "dir", "count", "missed"]
    assert lines[4].split()[:6] == ["0x123", "MotorStatus", "rx", "397", "3", "10.000"]
    assert lines[5].split()[:6] == ["0x555", "-", "rx", "200", "0", "20.000~"]
    assert lines[-2:] == [
        "missed frames (time of the first slot of each run, since the first frame):",
        "  0x123 MotorStatus rx: 3 missed (0.75 % of 400 slots of 10 ms) in 1 run, longest 3; "
        "at 2.000 s (3 in a row)",
    ]
    data = json.loads(out.read_text())
    check(data, RESULT_SCHEMA)
    assert [m["id_hex"] for m in data["messages"]] == ["0x123", "0x555"]


def test_cli_registered_and_errors_exit_2(tmp_path, capsys):
    from bevhil import cli

    assert cli.SUBCOMMANDS["jitter"] == "jitter"
    try:
        cli.build_parser()
    except ImportError as exc:  # another subcommand's module is not written yet
        pytest.skip(f"bevhil.cli.build_parser() fails: {exc}")
    assert cli.main(["jitter", str(tmp_path / "nope.asc")]) == 2
    err = capsys.readouterr().err
    assert err == f"error: {tmp_path / 'nope.asc'}: expected an existing CAN log file, but got no such file\n"
