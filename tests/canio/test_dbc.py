"""The project DBC loads, matches SIGNAL_MAP, and corrupted variants fail with exact messages."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import cantools
import pytest

from bevhil.canio.dbc import SIGNAL_MAP, check_signal_map, cycle_times_ms, load_and_check, load_dbc
from bevhil.errors import DbcError


def test_loads_strict_with_cantools(dbc_path):
    db = cantools.database.load_file(str(dbc_path), strict=True)
    assert db.buses[0].baudrate == 500_000
    assert {m.name for m in db.messages} == set(SIGNAL_MAP)
    for m in db.messages:
        assert not m.is_extended_frame and m.frame_id < 0x800
        assert m.length == 8
        for s in m.signals:
            assert s.byte_order == "little_endian"


def test_cantools_dump(dbc_path):
    exe = shutil.which("cantools", path=str(Path(sys.executable).parent))
    cmd = [exe] if exe else [sys.executable, "-m", "cantools"]
    out = subprocess.run(cmd + ["dump", str(dbc_path)], capture_output=True, text=True,
                         check=True).stdout
    assert "MotorCommand" in out and "PlantStatus" in out


def test_commands_have_higher_priority_than_statuses(db):
    ids = {m.name: m.frame_id for m in db.messages}
    rx = [ids[n] for n, spec in SIGNAL_MAP.items() if spec.direction == "rx"]
    tx = [ids[n] for n, spec in SIGNAL_MAP.items() if spec.direction == "tx"]
    assert max(rx) < min(tx)
    assert ids["MotorCommand"] == min(ids.values())


def test_cycle_times(db, dbc_path):
    expected = {"MotorCommand": 10, "BatteryStatus": 10, "MotorStatus": 10,
                "VehicleStatus": 20, "BatteryLimits": 100, "PlantStatus": 100}
    assert cycle_times_ms(db) == expected
    assert check_signal_map(db, dbc_path) == expected
    assert db.get_message_by_name("PlantControl").send_type == "Event"
    assert db.get_message_by_name("PlantControl").cycle_time is None
    for name in expected:
        assert db.get_message_by_name(name).send_type == "Cyclic"


def test_required_ranges(db):
    m = db.get_message_by_name("MotorCommand")
    sig = m.get_signal_by_name("TorqueRequest")
    assert sig.scale <= 0.1 and sig.minimum <= -300 and sig.maximum >= 300
    assert m.get_signal_by_name("Checksum").start == 56


def _variant(tmp_path: Path, text: str, *subs: tuple[str, str]) -> Path:
    for old, new in subs:
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / "x.dbc"
    path.write_text(text)
    return path


CASES = {
    "missing message": (
        [(" MotorStatus: 8", " MotorStat: 8")],
        '{p}: expected message "MotorStatus", but it is missing'),
    "missing signal": (
        [(" SG_ MotorSpeed :", " SG_ MotorSpd :")],
        '{p}: message "MotorStatus": expected signal "MotorSpeed", but it is missing'),
    "mis-sized counter": (
        [("AliveCounter : 48|4@1+", "AliveCounter : 48|3@1+")],
        '{p}: signal "AliveCounter" in message "MotorCommand": expected 4 bits, but got 3'),
    "too short signal": (
        [("SpeedRequest : 16|16@1-", "SpeedRequest : 16|12@1-")],
        '{p}: signal "SpeedRequest" in message "MotorCommand": '
        "expected at least 15 bits, but got 12"),
    "overlapping signals": (
        [("Enable : 36|1", "Enable : 35|1")],
        "{p}: expected a valid DBC file, but got "
        "The signals Enable and ControlMode are overlapping in message MotorCommand."),
    "unparseable": (
        [("BO_ 256 MotorCommand: 8 ECU", "BO_ 256 MotorCommand: eight ECU")],
        '{p}: expected a valid DBC file, but got Invalid syntax at line 39, column 23: '
        '"BO_ 256 MotorCommand: >>!<<eight ECU"'),
    "missing cycle time": (
        [('BA_ "GenMsgCycleTime" BO_ 528 10;\n', "")],
        '{p}: message "BatteryStatus": expected attribute "GenMsgCycleTime", '
        "but it is missing"),
    "zero cycle time": (
        [('BA_ "GenMsgCycleTime" BO_ 528 10;', 'BA_ "GenMsgCycleTime" BO_ 528 0;')],
        '{p}: message "BatteryStatus": expected "GenMsgCycleTime" > 0 ms, but got 0'),
    "unsigned current": (
        [("PackCurrent : 16|16@1-", "PackCurrent : 16|16@1+")],
        '{p}: signal "PackCurrent" in message "BatteryStatus": '
        "expected a signed signal, but got unsigned"),
    "narrow torque range": (
        [("TorqueRequest : 0|16@1- (0.1,0) [-3000|3000]",
          "TorqueRequest : 0|16@1- (0.1,0) [-200|200]")],
        '{p}: signal "TorqueRequest" in message "MotorCommand": '
        "expected a range covering -300..300 N*m, but got -200..200"),
    "coarse torque": (
        [("TorqueRequest : 0|16@1- (0.1,0)", "TorqueRequest : 0|16@1- (0.5,0)")],
        '{p}: signal "TorqueRequest" in message "MotorCommand": '
        "expected a resolution of 0.1 or finer, but got 0.5"),
    "wrong unit": (
        [('[0|1000] "V" ECU,TESTER', '[0|1000] "kV" ECU,TESTER')],
        '{p}: signal "PackVoltage" in message "BatteryStatus": expected unit "V", but got "kV"'),
    "renamed choice": (
        [('1 "Torque" 2 "Speed"', '1 "Trq" 2 "Speed"')],
        '{p}: signal "ControlMode" in message "MotorCommand": '
        'expected value 1 named "Torque", but got "Trq"'),
    "missing value table": (
        [('VAL_ 784 PlantState 0 "Init" 1 "Ready" 2 "Running" 3 "SafeState" 4 "Fault" ;\n',
          "")],
        '{p}: signal "PlantState" in message "PlantStatus": expected a value table with '
        "Init=0, Ready=1, Running=2, SafeState=3, Fault=4, but got none"),
    "wrong sender": (
        [(" MotorStatus: 8 PLANT", " MotorStatus: 8 ECU")],
        '{p}: message "MotorStatus": expected sender "PLANT", but got "ECU"'),
    "plant sends command": (
        [(" MotorCommand: 8 ECU", " MotorCommand: 8 PLANT")],
        '{p}: message "MotorCommand": expected a sender other than "PLANT", but got "PLANT"'),
    "big-endian": (
        [("SOC : 32|16@1+", "SOC : 39|16@0+")],
        '{p}: signal "SOC" in message "BatteryStatus": '
        "expected little_endian byte order, but got big_endian"),
    "signal beyond DLC": (
        [(" MotorCommand: 8 ECU", " MotorCommand: 6 ECU")],
        "{p}: expected a valid DBC file, but got "
        "The signal AliveCounter does not fit in message MotorCommand."),
}


@pytest.mark.parametrize("case", list(CASES))
def test_corrupted_variants(tmp_path, dbc_text, case):
    subs, template = CASES[case]
    path = _variant(tmp_path, dbc_text, *subs)
    with pytest.raises(DbcError) as info:
        load_and_check(path)
    assert str(info.value) == template.format(p=path)
    assert "\n" not in str(info.value)


def test_missing_file(tmp_path):
    path = tmp_path / "none.dbc"
    with pytest.raises(DbcError) as info:
        load_dbc(path)
    assert str(info.value) == (f"{path}: expected a readable DBC file, but got "
                               "FileNotFoundError: No such file or directory")
