"""Codec round trips against cantools' own encode/decode, for every message of the DBC."""

from __future__ import annotations

import math

import pytest
from crccheck.crc import Crc8SaeJ1850
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bevhil.canio.codec import COMMAND_SIGNALS, Codec, Reason
from bevhil.canio.dbc import SIGNAL_MAP, signal_range

MESSAGES = list(SIGNAL_MAP)
SETTINGS = settings(max_examples=150, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


def _sig(db, msg_name, sig_name):
    return db.get_message_by_name(msg_name).get_signal_by_name(sig_name)


def _values(data, db, msg_name, names):
    out = []
    for n in names:
        lo, hi = signal_range(_sig(db, msg_name, n))
        out.append(data.draw(st.floats(lo, hi, allow_nan=False), label=n))
    return out


@pytest.mark.parametrize("msg_name", MESSAGES)
@SETTINGS
@given(data=st.data())
def test_our_encode_decodes_with_cantools(db, codec, msg_name, data):
    enc = codec.encoder(msg_name)
    values = _values(data, db, msg_name, enc.signal_names)
    frame = enc.encode(values)
    assert len(frame) == enc.dlc and enc.clamped == 0
    decoded = db.decode_message(enc.frame_id, frame, decode_choices=False)
    for n, v in zip(enc.signal_names, values):
        assert abs(decoded[n] - v) <= _sig(db, msg_name, n).scale * (1 + 1e-9), n
    if msg_name == "MotorCommand":
        assert decoded["Checksum"] == Crc8SaeJ1850.calc(frame[:7]) == frame[7]


@pytest.mark.parametrize("msg_name", MESSAGES)
@SETTINGS
@given(data=st.data())
def test_cantools_encode_decodes_with_ours(db, codec, msg_name, data):
    msg = db.get_message_by_name(msg_name)
    names = [s.name for s in msg.signals]
    values = dict(zip(names, _values(data, db, msg_name, names)))
    frame = msg.encode(values, strict=True)
    dec = codec.decoder(msg_name)
    ours = dec.decode_dict(frame)
    theirs = db.decode_message(msg.frame_id, frame, decode_choices=False)
    assert ours == theirs  # same raw * scale + offset, bit for bit
    for n, v in values.items():
        assert abs(ours[n] - v) <= _sig(db, msg_name, n).scale * (1 + 1e-9), n


@pytest.mark.parametrize("msg_name", MESSAGES)
@SETTINGS
@given(frame=st.binary(min_size=8, max_size=8))
def test_decode_any_bytes_like_cantools(db, codec, msg_name, frame):
    msg = db.get_message_by_name(msg_name)
    assert codec.decode(msg.frame_id, frame) == db.decode_message(
        msg.frame_id, frame, decode_choices=False)


def test_encode_clamps_to_dbc_range(codec):
    enc = codec.encoder("BatteryStatus")
    assert enc.signal_names == ("PackVoltage", "PackCurrent", "SOC")
    frame = enc.encode([1200.0, -5000.0, 50.0])
    assert enc.clamped == 0b011 and enc.clamp_count == 2 and enc.nonfinite_count == 0
    assert codec.decoder("BatteryStatus").decode(frame) == pytest.approx((1000.0, -1000.0, 50.0))
    enc.encode([400.0, 0.0, 50.0])
    assert enc.clamped == 0 and enc.clamp_count == 2


def test_encode_non_finite_is_defined(codec):
    enc = codec.encoder("MotorStatus")
    frame = enc.encode([math.nan, math.inf, -math.inf, math.nan, 3])
    assert enc.nonfinite_count == 4 and enc.clamped == 0b01111
    speed, torque, current, voltage, echo = codec.decoder("MotorStatus").decode(frame)
    assert (speed, voltage) == (0.0, 0.0)  # NaN -> the value of the range closest to 0
    assert torque == pytest.approx(3000.0) and current == pytest.approx(-3000.0)
    assert echo == 3
    enc2 = codec.encoder("BatteryStatus")
    frame = enc2.encode([math.nan, 0.0, math.nan])
    assert codec.decoder("BatteryStatus").decode(frame)[0] == 0.0


def test_no_wrap_at_the_top_of_a_32_bit_signal(codec):
    enc = codec.encoder("VehicleStatus")
    frame = enc.encode([0.0, 0.0, 1e12])
    odo = codec.decoder("VehicleStatus").decode(frame)[2]
    assert odo == pytest.approx(42949672.95)


def test_wrong_number_of_values(codec):
    with pytest.raises(ValueError, match=r'encoder "BatteryStatus": expected 3 values, '
                                         r"but got 2"):
        codec.encoder("BatteryStatus").encode([1.0, 2.0])


def test_custom_signal_order_and_unlisted_signals(codec):
    enc = codec.encoder("PlantStatus", ["SimTime", "PlantState"])
    frame = enc.encode([12.345, 2])
    d = codec.decode(enc.frame_id, frame)
    assert d["PlantState"] == 2 and d["SimTime"] == pytest.approx(12.345)
    assert d["CommandTimeout"] == 0 and d["LatenessMax"] == 0


def test_command_round_trip_and_frame_checks(codec):
    enc = codec.encoder("MotorCommand")
    assert enc.signal_names == COMMAND_SIGNALS
    frame = enc.encode([150.0, 3000.0, 1, 1, 5])
    assert frame.hex().upper() == "DC05B80B11000597"  # docs/can-interface.md example
    reason, values = codec.decode_command(frame)
    assert reason is Reason.OK and values == (150.0, 3000, 1, 1, 5)
    assert codec.decode_command(frame[:7]) == (Reason.WRONG_LENGTH, None)
    bad = bytearray(frame)
    bad[7] ^= 0x01
    assert codec.decode_command(bytes(bad)) == (Reason.BAD_CHECKSUM, None)
    bad = bytearray(frame)
    bad[5] |= 0x80  # reserved bit: covered by the CRC
    assert codec.decode_command(bytes(bad)) == (Reason.BAD_CHECKSUM, None)


def test_unknown_frame_id(codec):
    with pytest.raises(KeyError, match="0x7FF"):
        codec.decode(0x7FF, bytes(8))


def test_codec_metadata(codec):
    assert codec.command_frame_id == 0x100 and codec.command_dlc == 8
    assert codec.control_modes == frozenset({0, 1, 2})
    assert set(codec.message_names) == set(SIGNAL_MAP)
    assert isinstance(codec, Codec)


def test_numpy_input_same_bytes(codec):
    import numpy as np
    enc = codec.encoder("MotorStatus")
    values = [1234.5, -150.3, 200.1, 350.5, 7.0]
    assert enc.encode(np.array(values)) == enc.encode(values)


def test_from_file(dbc_path):
    codec = Codec.from_file(dbc_path)
    assert codec.cycle_times_ms["MotorCommand"] == 10
    assert "PlantControl" not in codec.cycle_times_ms
    cmd, grade, soc = codec.decoder("PlantControl").decode(bytes.fromhex("0126020000000000"))
    assert (cmd, grade, soc) == (1, pytest.approx(5.5), 0.0)
