"""Mappings of DBCs not written for bevhil's plant, against cantools as the oracle.

``TableCodec`` (the plant node's own encoder and frame check) encodes and cantools
decodes, and the other way round, for two DBCs:

- opendbc's ``tesla_model3_party.dbc`` (a production car's DBC, ``pip install opendbc``)
  with ``tests/data/tesla_model3_party.mapping.toml``: the command is ``DI_torque``
  (0x108, 2 N*m per bit, SNA -4096), Tesla's checksum (the byte sum of the other seven
  bytes and of the id's two bytes) and a 4-bit counter in every message;
- ``tests/data/synthetic_fd.dbc`` with ``synthetic_fd.mapping.toml``, written for these
  tests with what the Tesla DBC lacks: Motorola signals, negative scale factors with an
  offset, a multiplexed tx message, 29-bit ids, a 64-byte CAN FD frame.

Checksums are computed here, independently of bevhil (Tesla's formula, a bitwise CRC).
"""

from __future__ import annotations

import importlib.util
import math
import os
from pathlib import Path

import cantools
import numpy as np
import pytest

from bevhil.node.codec import TableCodec
from bevhil.node.mapping import load_mapping

DATA = Path(__file__).resolve().parents[1] / "data"
SYNTH_DBC = DATA / "synthetic_fd.dbc"
SYNTH_MAP = DATA / "synthetic_fd.mapping.toml"
TESLA_MAP = DATA / "tesla_model3_party.mapping.toml"
RPM = 60.0 / (2.0 * math.pi)


def tesla_dbc() -> Path:
    """opendbc's tesla_model3_party.dbc (the ``test`` extra installs opendbc)."""
    spec = importlib.util.find_spec("opendbc")
    if spec is None:
        why = "opendbc is not installed (pip install opendbc; it is in the test extra)"
        if os.environ.get("CI", "").strip().lower() in ("1", "true", "yes"):
            pytest.fail(f"{why}; CI=true, so this is a failure, not a skip", pytrace=False)
        pytest.skip(why)
    return Path(spec.submodule_search_locations[0]) / "dbc" / "tesla_model3_party.dbc"


def tesla_checksum(frame_id: int, data: bytes, checksum_byte: int) -> int:
    """Tesla's checksum (opendbc's ``tesla_checksum``), written out here as the oracle."""
    total = (frame_id & 0xFF) + ((frame_id >> 8) & 0xFF)
    total += sum(b for i, b in enumerate(data) if i != checksum_byte)
    return total & 0xFF


def crc(data: bytes, width: int, poly: int, init: int, xorout: int) -> int:
    """A plain bitwise MSB-first CRC (not reflected)."""
    top, mask = 1 << (width - 1), (1 << width) - 1
    reg = init
    for byte in data:
        reg ^= byte << (width - 8)
        for _ in range(8):
            reg = ((reg << 1) ^ poly) & mask if reg & top else (reg << 1) & mask
    return reg ^ xorout


def crc8_h2f(data: bytes) -> int:
    return crc(data, 8, 0x2F, 0xFF, 0xFF)


def crc16_ccitt_false(data: bytes) -> int:
    return crc(data, 16, 0x1021, 0xFFFF, 0x0000)


def test_the_oracles_own_check_values():
    assert crc8_h2f(b"123456789") == 0xDF          # CRC-8/AUTOSAR
    assert crc16_ccitt_false(b"123456789") == 0x29B1  # CRC-16/IBM-3740
    # a DI_torque frame with counter 5 and 100 N*m: 0x25 + 0x03 + 0x08 + 0x01
    assert tesla_checksum(0x108, bytes.fromhex("0025030000000000"), 0) == 0x31


@pytest.fixture(scope="module")
def tesla():
    dbc = tesla_dbc()
    return load_mapping(TESLA_MAP, dbc=dbc), cantools.database.load_file(dbc)


@pytest.fixture(scope="module")
def synth():
    return load_mapping(SYNTH_MAP), cantools.database.load_file(SYNTH_DBC)


# ---------------------------------------------------------------- Tesla

def test_tesla_command_encoded_by_the_table_codec_decodes_in_cantools(tesla):
    mapping, db = tesla
    codec = TableCodec(mapping)
    assert (codec.frame_id("DI_torque"), codec.is_extended("DI_torque"),
            codec.is_fd("DI_torque"), codec.length("DI_torque")) == (0x108, False, False, 8)
    rng = np.random.default_rng(1)
    for i, torque in enumerate([0.0, 1.0, -1.0, 99.0, -250.4, 7500.0, -7500.0,
                                *rng.uniform(-7500, 7500, 40)]):
        counter = i % 16
        data = codec.encode("DI_torque", {"torque_request": torque, "mode": "torque",
                                          "enable": 1}, counter=counter)
        got = db.decode_message(0x108, data, decode_choices=False)
        assert got["DI_torqueCommand"] == 2 * round(torque / 2), torque  # 2 N*m per bit
        assert got["DI_torqueCounter"] == counter
        assert got["DI_torqueChecksum"] == data[0] == tesla_checksum(0x108, data, 0)
        assert got["DI_torqueActual"] == 0 and got["DI_axleSpeed"] == 0  # unbound: raw 0


def test_tesla_command_from_cantools_is_accepted_and_a_bad_checksum_is_not(tesla):
    mapping, db = tesla
    codec = TableCodec(mapping)
    msg = db.get_message_by_name("DI_torque")
    for counter, torque in enumerate([0, 2, -2, 150, -3000, 7500]):
        data = bytearray(msg.encode({"DI_torqueChecksum": 0, "DI_torqueCounter": counter,
                                     "DI_torqueCommand": torque, "DI_torqueActual": 0,
                                     "DI_axleSpeed": 0}))
        data[0] = tesla_checksum(0x108, data, 0)
        name, reason, vals = codec.check(0x108, bytes(data))
        assert (name, reason) == ("DI_torque", "OK")
        assert vals == {"torque_request": torque, "mode": 1.0, "enable": 1.0}
        data[0] ^= 0x01
        assert codec.check(0x108, bytes(data))[1] == "BAD_CHECKSUM"
    # the SNA value of DI_torqueCommand is not a torque
    data = bytearray(msg.encode({"DI_torqueChecksum": 0, "DI_torqueCounter": 0,
                                 "DI_torqueCommand": "SNA", "DI_torqueActual": 0,
                                 "DI_axleSpeed": 0}))
    data[0] = tesla_checksum(0x108, data, 0)
    assert codec.check(0x108, bytes(data))[1] == "OUT_OF_RANGE"
    assert codec.check(0x108, bytes(data[:7]))[1] == "WRONG_LENGTH"
    assert codec.check(0x108, bytes(data), extended=True)[1] == "WRONG_ID"


def test_tesla_status_messages_decode_in_cantools(tesla):
    mapping, db = tesla
    codec = TableCodec(mapping)
    states = {"init": "DI_SYS_UNAVAILABLE", "ready": "DI_SYS_STANDBY",
              "running": "DI_SYS_ENABLE", "safe_state": "DI_SYS_ABORT",
              "fault": "DI_SYS_FAULT"}
    for i, v in enumerate([0.0, 0.5, 3.3, 12.0, 27.78, 40.0, -1.0]):
        state = list(states)[i % 5]
        out = {"vehicle_speed": v, "plant_state": state}
        # DI_speed: kph, 0.08 per bit, offset -40; the display speed in whole km/h
        data = codec.encode("DI_speed", out)
        got = db.decode_message(0x257, data)
        assert got["DI_vehicleSpeed"] == pytest.approx(v * 3.6, abs=0.04 + 1e-9)
        assert got["DI_uiSpeed"] == max(0, round(v * 3.6))
        assert got["DI_uiSpeedUnits"] == "DI_SPEED_KPH"
        assert got["DI_speedCounter"] == i % 16  # the codec's own counter advances per frame
        assert got["DI_speedChecksum"] == tesla_checksum(0x257, data, 0)
        # DI_systemStatus: the plant state through the DBC's value table
        data = codec.encode("DI_systemStatus", out)
        got = db.decode_message(0x118, data)
        assert got["DI_systemState"] == states[state]
        assert got["DI_gear"] == "DI_GEAR_D"
        assert got["DI_systemStatusChecksum"] == tesla_checksum(0x118, data, 0)
        # ESP_wheelSpeeds: 13-bit fields across bytes, the checksum in the last byte
        data = codec.encode("ESP_wheelSpeeds", out)
        got = db.decode_message(0x175, data)
        for wheel in ("FrL", "FrR", "ReL", "ReR"):
            assert got[f"ESP_wheelSpeed{wheel}"] == pytest.approx(max(0.0, v * 3.6), abs=0.02 + 1e-9)
        assert got["ESP_wheelSpeedsChecksum"] == tesla_checksum(0x175, data, 7)
        assert got["ESP_wheelSpeedsCounter"] == i % 16


def test_tesla_status_frames_from_cantools_decode_to_si(tesla):
    mapping, db = tesla
    codec = TableCodec(mapping)
    msg = db.get_message_by_name("DI_speed")
    data = bytearray(msg.encode({"DI_speedChecksum": 0, "DI_speedCounter": 3,
                                 "DI_vehicleSpeed": 36.0, "DI_uiSpeed": 36,
                                 "DI_uiSpeedUnits": 1}))
    data[0] = tesla_checksum(0x257, data, 0)
    name, reason, vals = codec.check(0x257, bytes(data))
    assert (name, reason) == ("DI_speed", "OK")
    assert vals["vehicle_speed"] == pytest.approx(10.0)
    msg = db.get_message_by_name("DI_systemStatus")
    sig = {s.name: 0 for s in msg.signals}
    sig.update(DI_systemState="DI_SYS_ABORT", DI_systemStatusCounter=9)
    data = bytearray(msg.encode(sig))
    data[0] = tesla_checksum(0x118, data, 0)
    assert codec.check(0x118, bytes(data))[1:] == ("OK", {"plant_state": 3.0})  # safe_state


# ---------------------------------------------------------------- the synthetic DBC

OUT = dict(pack_voltage=301.2, pack_current=-12.5, soc=0.753, cell_voltage=3.71,
           max_discharge_current=200.0, max_charge_current=150.0, motor_speed=100.0,
           motor_torque=-45.3, vehicle_speed=-1.2, plant_state="running",
           command_timeout=0, checksum_error=1, counter_error=0, out_of_range=1, overrun=0,
           battery_limit=1, command_counter_echo=7, sim_time=12.345, odometer=1234.567,
           pack_power=-30000.0, position=-5.5, grade=0.05, elevation=-3.0)
#: signal -> (output, SI -> DBC unit)
SYNTH_SIGNALS = {
    "PT_BattVoltage": ("pack_voltage", lambda x: x),
    "PT_BattCurrent": ("pack_current", lambda x: x),
    "PT_BattSOC": ("soc", lambda x: 100.0 * x),
    "PT_CellVoltage": ("cell_voltage", lambda x: x),
    "PT_MaxDischarge": ("max_discharge_current", lambda x: x),
    "PT_MaxCharge": ("max_charge_current", lambda x: x),
    "FD_MotorSpeed": ("motor_speed", lambda x: x * RPM),
    "FD_MotorTorque": ("motor_torque", lambda x: x),
    "FD_VehicleSpeed": ("vehicle_speed", lambda x: 3.6 * x),
    "FD_CmdTimeout": ("command_timeout", lambda x: x),
    "FD_ChecksumErr": ("checksum_error", lambda x: x),
    "FD_CounterErr": ("counter_error", lambda x: x),
    "FD_OutOfRange": ("out_of_range", lambda x: x),
    "FD_Overrun": ("overrun", lambda x: x),
    "FD_BattLimit": ("battery_limit", lambda x: x),
    "FD_CounterEcho": ("command_counter_echo", lambda x: x),
    "FD_SimTime": ("sim_time", lambda x: x),
    "FD_Odometer": ("odometer", lambda x: x),
    "FD_PackPower": ("pack_power", lambda x: x),
    "FD_Position": ("position", lambda x: x),
    "FD_Grade": ("grade", lambda x: 100.0 * math.tan(x)),
    "FD_Elevation": ("elevation", lambda x: x),
}


def _expect(db_msg, decoded: dict, out: dict) -> None:
    for name, phys in decoded.items():
        if name not in SYNTH_SIGNALS:
            continue
        qty, conv = SYNTH_SIGNALS[name]
        lsb = abs(db_msg.get_signal_by_name(name).scale)
        assert phys == pytest.approx(conv(out[qty]), abs=lsb / 2 + 1e-9), name


def test_synthetic_mapping_has_the_features(synth):
    mapping, db = synth
    cmd = mapping.command
    assert cmd.extended and cmd.frame_id == 0x18DA0DF1 and not cmd.fd
    mux, fd = mapping.tx
    assert mux.mux_values == (0, 1, 2) and not mux.extended
    assert fd.extended and fd.fd and fd.brs and fd.length == 64
    big = [s.name for m in db.messages for s in m.signals if s.byte_order == "big_endian"]
    assert {"VCU_TorqueReq", "VCU_SpeedReq", "PT_BattCurrent", "FD_MotorSpeed",
            "FD_Odometer", "FD_PackPower"} <= set(big)
    assert db.get_message_by_name("PT_BattMux").get_signal_by_name(
        "PT_BattCurrent").scale < 0
    codec = TableCodec(mapping)
    assert codec.is_extended("VCU_TorqueReq") and codec.is_fd("PT_DriveStatusFD")
    assert codec.length("PT_DriveStatusFD") == 64


def test_multiplexed_motorola_message_with_a_negative_scale(synth):
    mapping, db = synth
    codec = TableCodec(mapping)
    msg = db.get_message_by_name("PT_BattMux")
    rng = np.random.default_rng(2)
    muxes = []
    for _ in range(12):
        out = dict(OUT, pack_voltage=rng.uniform(0, 1000), pack_current=rng.uniform(-1600, 1600),
                   soc=rng.uniform(0, 1), cell_voltage=rng.uniform(0, 5),
                   max_discharge_current=rng.uniform(0, 3000),
                   max_charge_current=rng.uniform(0, 3000))
        data = codec.encode("PT_BattMux", out)
        got = db.decode_message(0x3A0, data)
        muxes.append(got["PT_MuxId"])
        assert set(got) == {"PT_MuxId", *{0: ("PT_BattVoltage", "PT_BattCurrent"),
                                         1: ("PT_BattSOC", "PT_CellVoltage"),
                                         2: ("PT_MaxDischarge", "PT_MaxCharge")}[muxes[-1]]}
        _expect(msg, got, out)
        # and back: the codec reads what it wrote (only the signals of this mux value)
        name, reason, vals = codec.check(0x3A0, data)
        assert reason == "OK"
        for sig in got:
            if sig in SYNTH_SIGNALS:
                qty = SYNTH_SIGNALS[sig][0]
                lsb = abs(msg.get_signal_by_name(sig).scale)
                assert vals[qty] == pytest.approx(out[qty], abs=lsb)  # soc: 0.1 % of a fraction
    assert muxes == [0, 1, 2] * 4  # the plant cycles through its mux values
    # the current's raw value runs backwards: raw 0 is +1600 A
    assert msg.get_signal_by_name("PT_BattCurrent").offset == 1600
    data = codec.encode("PT_BattMux", dict(OUT, pack_current=1600.0))  # mux 0 again
    assert data[0] == 0 and data[3:5] == b"\x00\x00"
    # cantools-encoded frames of every mux value decode to SI
    for mux_id, sigs in ((0, {"PT_BattVoltage": 350.5, "PT_BattCurrent": -80.25}),
                         (1, {"PT_BattSOC": 55.5, "PT_CellVoltage": 3.25}),
                         (2, {"PT_MaxDischarge": 420.0, "PT_MaxCharge": 90.5})):
        data = msg.encode({"PT_MuxId": mux_id, **sigs})
        name, reason, vals = codec.check(0x3A0, data)
        assert reason == "OK"
        for sig, phys in sigs.items():
            qty, conv = SYNTH_SIGNALS[sig]
            assert conv(vals[qty]) == pytest.approx(phys, abs=1e-9)


def test_29_bit_motorola_command_both_ways(synth):
    mapping, db = synth
    codec = TableCodec(mapping)
    msg = db.get_message_by_name("VCU_TorqueReq")
    fid = msg.frame_id
    assert fid == 0x18DA0DF1 and msg.is_extended_frame
    # bevhil encodes, cantools decodes
    for i, (torque, speed) in enumerate([(0.0, 0.0), (-12.35, 50.0), (1000.0, -1600.0),
                                         (-1000.0, 1675.0), (0.05, 0.0)]):
        mode = ("off", "torque", "speed")[i % 3]
        data = codec.encode("VCU_TorqueReq", {"torque_request": torque, "speed_request": speed,
                                              "mode": mode, "enable": i % 2}, counter=i)
        got = db.decode_message(fid, data)
        assert got["VCU_TorqueReq"] == pytest.approx(torque, abs=0.025 + 1e-9)
        assert got["VCU_SpeedReq"] == pytest.approx(speed * RPM, abs=0.25 + 1e-9)
        assert got["VCU_Mode"] == mode.capitalize()
        assert got["VCU_Enable"] == i % 2 and got["VCU_Counter"] == i
        assert got["VCU_Checksum"] == data[0] == crc8_h2f(data[1:])
    # cantools encodes (checksum computed here), bevhil checks
    for counter in range(16):
        torque, rpm = 0.05 * (counter * 397 - 3000), 16000.0 - 0.5 * counter * 1111
        data = bytearray(msg.encode({"VCU_Checksum": 0, "VCU_Counter": counter,
                                     "VCU_Mode": "Torque", "VCU_Enable": 1,
                                     "VCU_TorqueReq": torque, "VCU_SpeedReq": rpm}))
        data[0] = crc8_h2f(data[1:])
        name, reason, vals = codec.check(fid, bytes(data), extended=True)
        assert (name, reason) == ("VCU_TorqueReq", "OK")
        assert vals["torque_request"] == pytest.approx(torque, abs=1e-9)
        assert vals["speed_request"] * RPM == pytest.approx(rpm, abs=1e-9)
        assert vals["mode"] == 1.0 and vals["enable"] == 1.0
        assert codec.check(fid, bytes(data), extended=False)[1] == "WRONG_ID"  # 11/29 bits
        bad = bytearray(data)
        bad[7] = 0x01  # a bit no signal covers
        bad[0] = crc8_h2f(bad[1:])
        assert codec.check(fid, bytes(bad), extended=True)[1] == "RESERVED_BITS"
        bad = bytearray(data)
        bad[0] ^= 0x80
        assert codec.check(fid, bytes(bad), extended=True)[1] == "BAD_CHECKSUM"


def test_64_byte_fd_frame_both_ways(synth):
    mapping, db = synth
    codec = TableCodec(mapping)
    msg = db.get_message_by_name("PT_DriveStatusFD")
    fid = msg.frame_id
    assert msg.is_fd and msg.is_extended_frame and msg.length == 64
    rng = np.random.default_rng(3)
    for i in range(20):
        out = dict(OUT, motor_speed=rng.uniform(-1600, 1600), motor_torque=rng.uniform(-3000, 3000),
                   vehicle_speed=rng.uniform(-80, 80), sim_time=rng.uniform(0, 1e5),
                   odometer=rng.uniform(0, 1e6), pack_power=rng.uniform(-8e6, 8e6),
                   position=rng.uniform(-2e6, 2e6), grade=rng.uniform(-0.7, 0.7),
                   elevation=float(rng.integers(-128, 128)),
                   plant_state=("init", "ready", "running", "safe_state", "fault")[i % 5],
                   command_counter_echo=i % 16, command_timeout=i % 2, overrun=(i + 1) % 2)
        data = codec.encode("PT_DriveStatusFD", out)
        assert len(data) == 64
        got = db.decode_message(fid, data)
        _expect(msg, got, out)
        assert got["FD_PlantState"] == ("Init", "Ready", "Running", "Safe", "Fault")[i % 5]
        assert got["FD_Counter"] == i
        assert got["FD_Checksum"] == crc16_ccitt_false(data[2:])
        assert data[42:63] == bytes(21)  # unused bytes stay 0
    # cantools encodes, bevhil checks
    sig = {s.name: 0 for s in msg.signals}
    sig.update(FD_MotorSpeed=-955.5, FD_VehicleSpeed=12.34, FD_PlantState="Safe",
               FD_CmdTimeout=1, FD_SimTime=77.125, FD_Odometer=4321.5, FD_PackPower=-123456,
               FD_Position=-9.75, FD_Grade=-4.5, FD_Elevation=-17, FD_CounterEcho=12)
    data = bytearray(msg.encode(sig))
    data[0:2] = crc16_ccitt_false(data[2:]).to_bytes(2, "little")
    name, reason, vals = codec.check(fid, bytes(data), extended=True, fd=True)
    assert (name, reason) == ("PT_DriveStatusFD", "OK")
    assert vals["motor_speed"] * RPM == pytest.approx(-955.5)
    assert vals["vehicle_speed"] * 3.6 == pytest.approx(12.34)
    assert vals["plant_state"] == 3.0 and vals["command_timeout"] == 1.0
    assert vals["sim_time"] == pytest.approx(77.125) and vals["odometer"] == pytest.approx(4321.5)
    assert vals["pack_power"] == -123456.0 and vals["position"] == pytest.approx(-9.75)
    assert 100.0 * math.tan(vals["grade"]) == pytest.approx(-4.5)
    assert vals["elevation"] == -17.0 and vals["command_counter_echo"] == 12.0
    assert codec.decode(fid, bytes(data), extended=True)["sim_time"] == pytest.approx(77.125)
    # an FD message is not accepted as a classic frame, nor with another length
    assert codec.check(fid, bytes(data), extended=True, fd=False)[1] == "WRONG_FORMAT"
    assert codec.check(fid, bytes(data[:48]), extended=True, fd=True)[1] == "WRONG_LENGTH"
