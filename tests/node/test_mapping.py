"""The mapping file: every check gives one exact line; the starter writes mappings that load."""

from __future__ import annotations

import copy
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from bevhil.canio.dbc import load_dbc
from bevhil.errors import ConfigError
from bevhil.node.mapping import default_mapping_path, load_mapping, mapping_from_dict
from bevhil.node.starter import starter_mapping
from bevhil.node.tables import build_tables

ROOT = Path(__file__).resolve().parents[2]
DBC = ROOT / "dbc" / "bevhil.dbc"
BASE = tomllib.loads(default_mapping_path().read_text())


def check(mutate) -> str:
    data = copy.deepcopy(BASE)
    mutate(data)
    with pytest.raises(ConfigError) as info:
        build_tables(mapping_from_dict(data, "m.toml", ROOT / "dbc"), 1e-3)
    return str(info.value)


def tx(data, i):
    return data["tx"][i]


CASES = [
    (lambda d: tx(d, 0)["signals"].__setitem__("MotorSped", "motor_speed"),
     'm.toml: tx[0] MotorStatus.signals.MotorSped: expected a signal of MotorStatus (MotorSpeed, '
     'MotorTorque, MotorCurrent, MotorVoltage, CommandCounterEcho), but got "MotorSped"'),
    (lambda d: tx(d, 1)["signals"].__setitem__("SOC", {"output": "soc", "unit": "Ah"}),
     "m.toml: tx[1] BatteryStatus.signals.SOC.unit: expected its unit to be one for soc ('', '1', "
     "'-', '%'), or factor = ..., but got \"Ah\""),
    (lambda d: tx(d, 1)["signals"].__setitem__("SOC", {"value": 300}),
     "m.toml: tx[1] BatteryStatus.signals.SOC.value: expected a value in SOC's range [0, 100], "
     "but got 300.0"),
    (lambda d: tx(d, 0).__setitem__("message", "MotorStatuss"),
     'm.toml: tx[0].message: expected a message of the DBC (similar: MotorCommand, MotorStatus), '
     'but got "MotorStatuss"'),
    (lambda d: d["tx"].append({"message": "MotorCommand"}),
     "m.toml: tx MotorCommand: expected a message the plant does not also receive, but got "
     "<MotorCommand on bus main>"),
    (lambda d: d["tx"].append({"message": "MotorStatus"}),
     "m.toml: tx MotorStatus: expected each message sent once, but got <MotorStatus twice on bus main>"),
    (lambda d: d["command"]["signals"].__setitem__("torque_request", "AliveCounter"),
     "m.toml: command MotorCommand.signals.torque_request.signal: expected a signal not bound "
     'already (AliveCounter carries the counter), but got "AliveCounter"'),
    (lambda d: d["command"]["checksum"].__setitem__("scheme", "crc9"),
     "m.toml: command MotorCommand.checksum.scheme: expected one of none, crc, crc8_sae_j1850, "
     "crc8_h2f, crc16_ccitt_false, crc32, autosar_p1, autosar_p2, autosar_p5, xor8, sum8, but got \"crc9\""),
    (lambda d: d["command"]["checksum"].__setitem__("scheme", "crc16_ccitt_false"),
     "m.toml: command MotorCommand.checksum checksum field: expected 16 bits (the width of "
     "crc16_ccitt_false), but got 8 bits"),
    (lambda d: tx(d, 4)["signals"].__setitem__(
        "PlantState", {"output": "plant_state", "values": {"init": 0, "ready": 1}}),
     "m.toml: tx[4] PlantStatus.signals.PlantState.values: expected a raw value for every member "
     "(init, ready, running, safe_state, fault), but got <none for running, safe_state, fault>"),
    (lambda d: tx(d, 4)["signals"].__setitem__("PlantState", {"output": "plant_state", "values": {
        "init": 0, "ready": 1, "running": 2, "safe_state": 3, "fault": 40}}),
     "m.toml: tx[4] PlantStatus.signals.PlantState.values.fault: expected a raw value PlantState "
     "can carry (0..15), but got 40"),
    (lambda d: d["command"]["signals"].__setitem__("mode", {"signal": "ControlMode", "values": {"off": "Of"}}),
     "m.toml: command MotorCommand.signals.mode.values.off: expected a name of ControlMode's "
     'value table (Off, Torque, Speed), but got "Of"'),
    (lambda d: d.__setitem__("extra", 1),
     "m.toml: extra: expected one of the keys buses, command, control, dbc, tx, but got <unknown key 'extra'>"),
    (lambda d: tx(d, 0).__setitem__("cycle_ms", 3.5),
     "loop.rate_hz: expected a rate at which every DBC cycle time is a whole number of loop "
     "periods, but got 1000 Hz (MotorStatus: 3.5 ms = 3.5 periods)"),
    (lambda d: tx(d, 1)["signals"].__setitem__("PackCurrent", {"output": "motor_current", "positive": "charge"}),
     'm.toml: tx[1] BatteryStatus.signals.PackCurrent.positive: expected positive only for '
     'pack_current or pack_power, but got "charge"'),
    (lambda d: tx(d, 0).__setitem__("bus", "bms"),
     'm.toml: tx[0] MotorStatus.bus: expected one of the buses main, but got "bms"'),
    (lambda d: d.__setitem__("buses", {"bms": {}}),
     'm.toml: buses.bms.channel: expected a channel for a bus other than main, but got <none>'),
]


@pytest.mark.parametrize("mutate, message", CASES)
def test_each_error_is_one_exact_line(mutate, message):
    assert check(mutate) == message


def test_the_default_mapping_loads_and_says_what_it_binds():
    m = load_mapping(default_mapping_path(), DBC)
    assert (m.command.name, m.control.name) == ("MotorCommand", "PlantControl")
    assert [t.name for t in m.tx] == ["MotorStatus", "BatteryStatus", "VehicleStatus",
                                      "BatteryLimits", "PlantStatus"]
    t = build_tables(m, 1e-3)
    assert t.schedule() == [("MotorStatus", 0x200, 10, 0), ("BatteryStatus", 0x210, 10, 1),
                            ("VehicleStatus", 0x220, 20, 2), ("BatteryLimits", 0x300, 100, 3),
                            ("PlantStatus", 0x310, 100, 4)]
    # MotorCommand bits 37..47 and 52..55 carry no signal: they must be 0 on receive
    assert m.command.reserved_mask == bytes([0, 0, 0, 0, 0xE0, 0xFF, 0xF0, 0])


def test_the_starter_of_bevhils_dbc_loads(tmp_path):
    text = starter_mapping(load_dbc(DBC), str(DBC), command="MotorCommand", control="PlantControl")
    path = tmp_path / "m.toml"
    path.write_text(text)
    m = load_mapping(path)
    assert m.command.counter is not None and m.command.checksum is not None
    binds = {b.field.name: b.quantity for t in m.tx for b in t.bindings if b.kind == "quantity"}
    assert binds["PackVoltage"] == "pack_voltage" and binds["SOC"] == "soc"
    assert binds["VehicleSpeed"] == "vehicle_speed"


def test_the_mapping_command_writes_a_file_that_check_config_accepts(tmp_path):
    out = tmp_path / "m.toml"
    cli = [sys.executable, "-m", "bevhil"]
    r = subprocess.run([*cli, "mapping", str(DBC), "--command", "MotorCommand", "-o", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[bus]\nmapping = "{out.name}"\n')
    r = subprocess.run([*cli, "check-config", str(cfg)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"OK: {cfg}: mapping {out}, DBC ")
    r = subprocess.run([*cli, "mapping", str(DBC), "--command", "Nope"], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.startswith(f"error: {DBC}: message: expected one of MotorCommand, ")


def test_the_starter_loads_for_every_opendbc_dbc(tmp_path):
    opendbc = pytest.importorskip("opendbc", reason="opendbc (PyPI) ships production DBCs")
    folder = Path(opendbc.__file__).parent / "dbc"
    tried = 0
    for dbc in sorted(folder.glob("*.dbc")):
        try:
            db = load_dbc(dbc)
        except Exception:  # opendbc files that cantools' strict mode rejects
            continue
        try:
            text = starter_mapping(db, str(dbc))
        except ConfigError as exc:
            assert "expected the message that commands the plant" in str(exc)
            continue
        path = tmp_path / f"{dbc.stem}.toml"
        path.write_text(text)
        load_mapping(path)
        tried += 1
    assert tried >= 5
